"""The synthesis problem of a job spec, and one end-to-end solve of a forward jump."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import Tensor

from schemas.spec import JobSpec
from solver.bvh import format_bvh, parse_bvh
from solver.constraints import CLEARANCE, torque_excess
from solver.database import MotionDatabase
from solver.dynamics import GRAVITY, center_of_mass
from solver.kinematics import forward_kinematics
from solver.optimizer import OptimizerOptions
from solver.problem import (
    PROBE_STEP,
    build_problem,
    difference_matrices,
    initial_root_path,
    phase_samples,
    trajectory,
    trapezoid_weights,
)
from solver.rotation import heading_angle
from solver.synthesis import (
    StageEvaluator,
    quasi_newton_memory,
    sample_motion,
    stage_options,
    synthesize,
)
from tests.specs import BASIS, sketch_13_11


@pytest.fixture(scope="module")
def spec(jump_spec: JobSpec) -> JobSpec:
    return jump_spec


def test_differences_on_an_uneven_grid_are_exact_on_quadratics() -> None:
    t = np.concatenate((np.linspace(0.0, 0.4, 5), np.linspace(0.4, 0.5, 4)[1:], [0.8, 1.0]))
    d1, d2 = difference_matrices(t)
    x = 3.0 * t * t - 2.0 * t + 1.0
    np.testing.assert_allclose(d1 @ x, 6.0 * t - 2.0, atol=1e-9)
    np.testing.assert_allclose(d2 @ x, np.full_like(t, 6.0), atol=1e-7)
    np.testing.assert_allclose(d1 @ np.ones_like(t), 0.0, atol=1e-9)
    cubic = t**3
    interior = slice(1, -1)
    # Central differences on uneven steps are first-order for a cubic, as theory says.
    assert np.abs((d2 @ cubic - 6 * t)[interior]).max() < 6 * np.diff(t).max()
    assert trapezoid_weights(t).sum() == pytest.approx(t[-1])


def test_differences_stay_inside_their_contact_regime(db: MotionDatabase, spec: JobSpec) -> None:
    """No stance sample's stencil reaches a flight sample (the acceleration at a lift-off
    is the stance motion's), flights' stencils end on the boundary samples, and the
    velocity at a lift-off or touchdown is taken over the probe samples PROBE_STEP apart."""
    problem = build_problem(db, spec)
    flight = problem.flight.numpy()
    for d in (problem.d1.numpy(), problem.d2.numpy()):
        assert not (d[~flight][:, flight] != 0).any()
        inside = problem.flight_phase.numpy() >= 0
        window = np.zeros_like(flight)
        lift_off, touchdown = int(problem.lift_off[0]), int(problem.touchdown[0])
        window[lift_off : touchdown + 1] = True
        assert not (d[inside][:, ~window] != 0).any()
    times = problem.times.numpy()
    for side, stencil in enumerate(problem.velocity_stencil[0].numpy()):
        steps = np.diff(times[stencil])
        np.testing.assert_allclose(steps, PROBE_STEP, rtol=1e-6)
        assert not flight[stencil].any(), side
    # exact on quadratics inside each regime, the boundary samples included
    x = 3.0 * times**2 - times
    np.testing.assert_allclose(problem.d2.numpy() @ x, 6.0, atol=1e-5)
    np.testing.assert_allclose(problem.d1.numpy() @ x, 6.0 * times - 1.0, atol=1e-8)


def test_phase_boundaries_fall_on_samples(spec: JobSpec) -> None:
    times = phase_samples(spec)
    bounds = np.cumsum([0.0, *[p.duration for p in spec.phases]])
    for b in bounds:
        assert np.abs(times - b).min() < 1e-12
    assert np.all(np.diff(times) > 0)


def test_contacts_hold_where_ik_reaches(db: MotionDatabase, spec: JobSpec) -> None:
    """Within 0.02 x the reach limit's softness (solver.ik.ReachLimit) of the targets
    (flat feet: a lifted heel raises the support centre above the target)."""
    problem = build_problem(db, spec)
    flat = problem.initial.clone()
    flat[:, -2 * problem.control_points :] = 0.0  # the heel lifts, last of the unknowns
    motion = trajectory(problem, flat)
    fk = forward_kinematics(problem.skeleton, motion.q[0])
    checked = 0
    for side, foot in enumerate(problem.feet):
        R = fk.rotation[:, foot.joint]
        centre = fk.position[:, foot.joint] + (R @ torch.tensor(foot.centre))
        ok = problem.down[:, side] & (motion.reach_violation[0, :, side] == 0)
        assert torch.allclose(centre[ok], problem.targets[0, ok, side], atol=2e-5)
        yaw = heading_angle(R[ok])
        assert torch.allclose(
            torch.cos(yaw - problem.facing[0, ok, side]), torch.ones_like(yaw), atol=1e-9
        )
        checked += int(ok.sum())
    assert checked > 10


def test_problem_layout(db: MotionDatabase, spec: JobSpec) -> None:
    problem = build_problem(db, spec)
    steps = [max(round(p.duration * 15.0), 2 if p.is_flight else 1) for p in spec.phases]
    # two probe samples on the stance side of the lift-off and of the touchdown
    assert problem.samples == sum(steps) + 1 + 4
    assert (
        problem.num_unknowns
        == problem.initial.shape[1]
        == 10 * problem.d + 10 * 3 + 10 * 2 + 10 * 2
    )
    assert problem.flights == 1
    assert bool(problem.flight.any()) and bool(problem.down.all(-1).any())


def test_a_motion_without_a_flight_has_no_flight_samples(db: MotionDatabase) -> None:
    standing = sketch_13_11(db, frames=61)
    problem = build_problem(db, standing)
    assert len(standing.phases) == 1 and problem.flights == 0
    assert bool((problem.flight_phase == -1).all()) and not bool(problem.flight.any())
    assert problem.velocity_stencil.shape == (0, 2, 3)


def test_the_initial_root_stays_within_reach_of_the_planted_feet(
    db: MotionDatabase, spec: JobSpec
) -> None:
    """The initial guess's root keeps each stance's offset from its feet (blending from
    the start pose's to the end pose's): the legs reach their targets from the first
    guess on, where a straight line from start to end left them 33 cm short on 13_11."""
    problem = build_problem(db, spec)
    times = problem.times.numpy()
    start, end = problem.start[0, :3].numpy(), problem.end[0, :3].numpy()
    path = initial_root_path(spec, times, start, end)
    np.testing.assert_allclose(path[0], start, atol=1e-12)
    np.testing.assert_allclose(path[-1], end, atol=1e-12)
    lift_off, touchdown = int(problem.lift_off[0]), int(problem.touchdown[0])
    flight = path[lift_off : touchdown + 1, [0, 2]]
    steps = np.diff(flight, axis=0) / np.diff(times[lift_off : touchdown + 1])[:, None]
    np.testing.assert_allclose(steps, steps[0:1].repeat(len(steps), 0), atol=1e-9)  # linear
    motion = trajectory(problem, problem.initial)
    assert float(motion.reach_excess.max()) < 0.01


def test_flight_is_ballistic_and_starts_at_the_stance_motion(
    db: MotionDatabase, spec: JobSpec
) -> None:
    """In flight the centre of mass is on the parabola through the stance centres of mass
    at lift-off and touchdown: the second differences there equal gravity exactly."""
    problem = build_problem(db, spec)
    generator = torch.Generator().manual_seed(0)
    x = problem.initial + 0.05 * torch.randn(
        problem.num_unknowns, generator=generator, dtype=torch.float64
    )
    motion = trajectory(problem, x)
    com = center_of_mass(problem.body, motion.q[0])
    inner = torch.nonzero(problem.flight).flatten()
    acceleration = (problem.d2 @ com)[inner]
    gravity = torch.tensor(GRAVITY, dtype=torch.float64).expand_as(acceleration)
    assert torch.allclose(acceleration, gravity, atol=1e-9)
    # the velocity gap is what one-sided stance differences and the parabola disagree by
    initial = trajectory(problem, problem.initial)
    assert initial.velocity_gap.shape == (1, 1, 2, 3)
    assert float(initial.velocity_gap.abs().max()) > 0.1  # the guess does not push off
    # the samples on either side of the flight are the stance samples at lift-off/touchdown
    assert not bool(problem.flight[problem.lift_off].any())
    assert not bool(problem.flight[problem.touchdown].any())
    assert bool(problem.flight[problem.lift_off + 1].all())


def test_ground_clearance_is_each_joint_centres_height_above_the_ground(
    db: MotionDatabase, spec: JobSpec
) -> None:
    """The clearance rows equal CLEARANCE minus the joint heights of forward kinematics
    of the trajectory's channels (an independent path), for every joint above the
    ankles, in both stages."""
    problem = build_problem(db, spec)
    x = problem.initial.clone()
    root = problem.sizes()["coefficients"]
    x[0, root + 1 : root + 3 * problem.control_points : 3] -= 1.0  # sink the root a metre
    motion, dynamics, _, cons = StageEvaluator(problem, stage=1).evaluate(x)
    rows = [i for i, f in enumerate(cons.ineq_families) if f == "ground_clearance"]
    feet = {f.joint for f in problem.feet}
    below = set(feet)
    for j, parent in enumerate(problem.skeleton.parents):
        if parent in below:
            below.add(j)
    joints = [j for j in dynamics.kinematics.joints if j not in below]
    assert len(rows) == problem.samples * len(joints)
    heights = forward_kinematics(problem.skeleton, motion.q[0]).position[:, joints, 1]
    np.testing.assert_allclose(
        cons.ineq[0, rows].reshape(problem.samples, len(joints)).numpy(),
        (CLEARANCE - heights).numpy(),
        atol=1e-12,
    )
    assert float(cons.ineq[0, rows].max()) > 0  # the sunk root violates it
    stage2 = StageEvaluator(problem, stage=2).evaluate(x)[3]
    assert stage2.ineq_families[: len(cons.ineq_families)] == cons.ineq_families


@pytest.mark.parametrize("early_ground", [True, False], ids=["ground-first", "paper-split"])
def test_stage_two_adds_to_stage_one_what_the_split_leaves_for_it(
    db: MotionDatabase, spec: JobSpec, early_ground: bool
) -> None:
    """Stage 1 holds the ground-force constraints only with ``stage1_ground_forces``,
    never the torque limits or the flight's momentum; its rows are the first of stage
    2's, in the same order, whichever the split (stage 2 starts from its multipliers)."""
    solver = spec.solver.model_copy(update={"stage1_ground_forces": early_ground})
    problem = build_problem(db, spec.model_copy(update={"solver": solver}))
    x = problem.initial.clone()
    first = StageEvaluator(problem, stage=1).evaluate(x)[3]
    second = StageEvaluator(problem, stage=2).evaluate(x)[3]
    ground = {"ground_push", "friction_cone", "cop_in_support"}
    assert (ground <= set(first.ineq_families)) == early_ground
    assert not ground & set(first.ineq_families) or early_ground
    spin = {"flight_rotation", "flight_angular_momentum"}
    assert not ({"torque_limit"} | spin) & set(first.eq_families + first.ineq_families)
    assert ground | {"torque_limit"} <= set(second.ineq_families)
    assert all(second.eq_families.count(family) == 3 * problem.flights for family in spin)
    assert second.eq_families[: len(first.eq_families)] == first.eq_families
    assert second.ineq_families[: len(first.ineq_families)] == first.ineq_families
    torch.testing.assert_close(second.eq[:, : first.eq.shape[1]], first.eq)
    # Stage 2's root turns in flight as the momentum says (solver.flight): the rows that
    # read the flight's poses differ there, the rest are stage 1's.
    flight_poses = {"ground_clearance", "swing_foot"}
    same = [i for i, f in enumerate(first.ineq_families) if f not in flight_poses]
    torch.testing.assert_close(second.ineq[:, same], first.ineq[:, same])


def test_torque_rows_grow_linearly_beyond_the_limit_and_hold_within_it() -> None:
    generator = torch.Generator().manual_seed(3)
    torque = 300.0 * torch.randn(5, 7, 4, 3, generator=generator, dtype=torch.float64)
    bound = torch.tensor([80.0, 120.0, 200.0, 240.0], dtype=torch.float64)
    rows = torque_excess(torque, bound)
    size = np.linalg.norm(torque.numpy(), axis=-1)
    np.testing.assert_allclose(rows.numpy(), size / bound.numpy() - 1.0, rtol=1e-12, atol=1e-9)
    assert torch.equal(rows <= 0, torch.from_numpy(size <= bound.numpy()))
    # Linear in the torque's size: twice the torque, twice the row plus one.
    np.testing.assert_allclose(
        (torque_excess(2.0 * torque, bound) + 1.0).numpy(), 2.0 * (rows + 1.0).numpy()
    )
    at_rest = torch.zeros(1, 1, 4, 3, dtype=torch.float64, requires_grad=True)
    (gradient,) = torch.autograd.grad(torque_excess(at_rest, bound).sum(), at_rest)
    assert torch.equal(gradient, torch.zeros_like(gradient))


def test_evaluator_computes_each_point_once(db: MotionDatabase, spec: JobSpec) -> None:
    problem = build_problem(db, spec)
    evaluator = StageEvaluator(problem, stage=2)
    x = problem.initial.clone().requires_grad_(True)
    f, eq, ineq = evaluator.fun(x), evaluator.eq(x), evaluator.ineq(x)
    assert evaluator.evaluate(x)[2].total is f
    (f.sum() + eq.sum() + ineq.sum()).backward()
    assert x.grad is not None and bool(torch.isfinite(x.grad).all())


def test_evaluator_never_reads_another_points_values(db: MotionDatabase, spec: JobSpec) -> None:
    """Points computed from the optimizer's variables (``x = scale z``) are freed once
    evaluated while their graphs live on in the evaluator, so the next point may get the
    same ``id()``: each must still get its own objective and a gradient."""
    problem = build_problem(db, spec)
    evaluator = StageEvaluator(problem, stage=1)
    x = problem.initial * 1.0
    evaluator.fun(x)
    for step in range(1, 12):
        z = (problem.initial + 1e-3 * step).requires_grad_(True)
        del x  # freed last, so the next tensor made takes its place (CPython)
        x = z * 1.0
        value = evaluator.fun(x)
        with torch.no_grad():
            alone = StageEvaluator(problem, stage=1).fun(z.detach())
        assert float(value.detach()) == float(alone)
        (grad,) = torch.autograd.grad(value.sum(), z)
        assert bool(grad.abs().sum() > 0)


def test_a_short_solve_improves_on_the_initial_guess(db: MotionDatabase, spec: JobSpec) -> None:
    """Two short stages under a time limit: the objective and the stage-1 violation
    fall below the initial guess's, and the motion comes out as BVH at the spec's rate."""
    quick = spec.model_copy(
        update={"solver": spec.solver.model_copy(update={"time_limit_s": 6.0}), "output_fps": 30.0}
    )
    problem = build_problem(db, quick)
    with torch.no_grad():
        start = StageEvaluator(problem, 1).evaluate(problem.initial)
    initial_violation = float(torch.cat((start[3].eq.abs(), start[3].ineq.clamp_min(0)), -1).max())
    result = synthesize([quick], db)[0]
    assert [s.stage for s in result.stages] == [1, 2]
    assert result.stages[0].max_violation < initial_violation
    total = sum(p.duration for p in quick.phases)
    assert result.motion.num_frames == round(total * 30.0) + 1
    again = parse_bvh(format_bvh(result.motion), length_unit=result.motion.skeleton.length_unit)
    assert again.num_frames == result.motion.num_frames
    assert all(math.isfinite(v) for v in result.terms.values())


def test_synth_command_writes_the_best_motion_and_its_report(
    spec: JobSpec, db: MotionDatabase, mocap_dir, tmp_path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import json

    from typer.testing import CliRunner

    from service.cli import app
    from service.config import get_settings
    from solver.body import build_body
    from solver.check import check_motion

    monkeypatch.setenv("LOWDIM_MOCAP_DIR", str(mocap_dir))
    monkeypatch.setenv("LOWDIM_CACHE_DIR", str(tmp_path / "cache"))
    get_settings.cache_clear()
    quick = spec.model_copy(
        update={"solver": spec.solver.model_copy(update={"time_limit_s": 3.0}), "output_fps": 30.0}
    )
    path = tmp_path / "spec.json"
    path.write_text(quick.model_dump_json())
    out, report = tmp_path / "out.bvh", tmp_path / "report.json"
    result = CliRunner().invoke(app, ["synth", str(path), "-o", str(out), "--report", str(report)])
    get_settings.cache_clear()
    summary = json.loads(report.read_text())
    # A 3 s budget cannot converge: exit 1, yet the best motion and the report are written.
    assert result.exit_code == (0 if summary["converged"] else 1), result.output
    assert [s["stage"] for s in summary["stages"]] == [1, 2]
    assert summary["metres_per_unit"] == pytest.approx(0.01)
    motion = parse_bvh(out.read_bytes(), length_unit=0.01)
    assert motion.num_frames == round(sum(p.duration for p in quick.phases) * 30.0) + 1
    series = summary["series"]
    samples = len(series["times_s"])
    assert len(series["com_m"]) == len(series["foot_forces_n"]) == samples
    assert all(len(v) == samples for v in series["joint_torques_nm"].values())
    assert summary["validity"]["metrics"] and isinstance(summary["validity"]["passed"], bool)
    assert summary["body"]["model"] == "de Leva 1996"
    assert summary["basis"] == {"clips": BASIS, "dims": spec.basis.dims or summary["basis"]["dims"]}
    assert summary["basis"]["dims"] >= 1
    assert sum(summary["body"]["segments"].values()) == pytest.approx(quick.character.mass_kg)
    assert all(s["stationarity"] is None or s["stationarity"] >= 0 for s in summary["stages"])
    # The report's validity is that of the file written, to the last digit of every metric.
    record = db.get(quick.character.clip)
    body = build_body(motion.skeleton, record.convention, quick.character.mass_kg)
    check = check_motion(motion, quick, body, db=db)
    assert summary["validity"]["failures"] == list(check.failures)
    # The report's unknowns render the same file again.
    problem = build_problem(db, quick)
    unknowns = torch.tensor(summary["unknowns"], dtype=torch.float64)
    assert format_bvh(sample_motion(problem, unknowns, 30.0)) == out.read_text()


def test_series_split_the_stance_wrench_and_leave_flight_to_the_residual(
    db: MotionDatabase, spec: JobSpec
) -> None:
    """Identities: in stance the feet's forces add up to the root's residual force; in
    flight the feet carry nothing and the residual is reported instead."""
    from solver.objective import evaluate_dynamics
    from solver.synthesis import motion_series

    problem = build_problem(db, spec)
    series = motion_series(problem, problem.initial[0])
    # The series are the solved motion's: in flight the root turns as its momentum says.
    motion = trajectory(problem, problem.initial, conserve_momentum=True)
    root_force = evaluate_dynamics(problem, motion).root_force
    stance = problem.down.any(-1).numpy()
    np.testing.assert_allclose(
        series.foot_forces.sum(-2)[stance], root_force[0].detach().numpy()[stance], atol=1e-8
    )
    assert np.all(series.foot_forces[~stance] == 0)
    np.testing.assert_allclose(
        series.flight_residual[~stance, :3], root_force[0].detach().numpy()[~stance], atol=1e-8
    )
    assert np.all(series.flight_residual[stance] == 0)
    assert set(series.joint_torques) >= {problem.skeleton.names[leg.knee] for leg in problem.legs}


def test_stance_knees_have_a_limit_from_the_basis(db: MotionDatabase, spec: JobSpec) -> None:
    """The knee limit is the basis clips' deepest flexion plus a margin; its constraint
    reads the IK flexion in stance and nothing in the air."""
    from solver.constraints import constraints
    from solver.ik import knee_angle
    from solver.objective import evaluate_dynamics
    from solver.problem import KNEE_MARGIN

    problem = build_problem(db, spec)
    for side, leg in enumerate(problem.legs):
        deepest = -math.inf
        for clip in problem.basis.clips:
            motion = db.load(clip)
            fk = forward_kinematics(problem.skeleton, motion.channels_tensor())
            d = (fk.position[:, leg.ankle] - fk.position[:, leg.hip]).norm(dim=-1)
            deepest = max(deepest, float(knee_angle(leg, d)[0].max()))
        assert problem.knee_limit[side] == pytest.approx(deepest + KNEE_MARGIN)
        assert math.radians(60) < problem.knee_limit[side] < math.radians(175)
    motion = trajectory(problem, problem.initial)
    assert bool((motion.knee_excess[0][~problem.down] == 0).all())
    cons = constraints(problem, problem.initial, motion, evaluate_dynamics(problem, motion), 1)
    assert cons.ineq_families.count("knee_limit") == 2 * problem.samples


def test_the_mean_outside_the_space_moves_from_the_start_pose_to_the_end_pose(
    db: MotionDatabase, spec: JobSpec
) -> None:
    """``Qm(t) = P Q_pose(t) + B m``: outside the space the mean goes linearly from the
    start pose's part to the end pose's, so with the coefficients at the poses'
    projections (the pose constraints) the start and end poses hold in the full space;
    inside, the mean is the unknown ``m``."""
    from solver.constraints import pose_constraints
    from solver.problem import split_unknowns

    problem = build_problem(db, spec)
    B = torch.tensor(problem.basis.B)
    index = list(problem.basis.channel_index)
    mean = split_unknowns(problem, problem.initial).mean[0]
    # inside the space, the mean is the time average of the pose's coordinates
    coordinates = problem.spline @ problem.initial[0, : problem.control_points * problem.d].reshape(
        problem.control_points, problem.d
    )
    average = (problem.quadrature @ coordinates) / problem.quadrature.sum()
    assert torch.allclose(B.T @ mean, average, atol=1e-12)
    motion = trajectory(problem, problem.initial)
    values, _ = pose_constraints(problem, problem.initial, motion)
    assert values.abs().max() < 1e-9  # the initial guess starts and ends on the poses
    legs = {
        c
        for leg in problem.legs
        for joint in (leg.hip, leg.knee, leg.ankle)
        for c in problem.skeleton.rotation_channel_indices(joint)
    }
    free = [k for k, c in enumerate(index) if c not in legs]  # not driven by IK
    for sample, pose in ((0, problem.start), (-1, problem.end)):
        reached = motion.q[0, sample, index][free]
        assert torch.allclose(reached, pose[0, index][free], atol=1e-8)
    # halfway through, the mean's outside part is the average pose's
    average = 0.5 * (problem.start + problem.end)[0, index]
    assert torch.allclose(problem.mean_outside[0], average - B @ (B.T @ average), atol=1e-12)


def test_the_mean_inside_the_space_minimizes_the_prior(db: MotionDatabase, spec: JobSpec) -> None:
    """Equation 8 with the mean solved in closed form is the paper's prior at its best
    mean: along any shift ``e`` of the mean (and ``-e`` of the coefficients, which leaves
    the motion as it is) the prior is a parabola with its minimum at zero shift."""
    from solver.objective import evaluate_dynamics, objective_terms

    problem = build_problem(db, spec)
    generator = torch.Generator().manual_seed(3)
    x = problem.initial + 0.05 * torch.randn(
        problem.num_unknowns, generator=generator, dtype=torch.float64
    )
    motion = trajectory(problem, x)
    prior = objective_terms(problem, motion, evaluate_dynamics(problem, motion)).prior
    A = motion.coefficients[0]  # (S, d)
    variances = torch.tensor(problem.basis.eigenvalues[: problem.d])
    dt = problem.quadrature

    def shifted_prior(s: float, e: Tensor) -> float:
        return float(((((A - s * e) ** 2) / variances).sum(-1) * dt).sum())

    assert shifted_prior(0.0, torch.zeros(problem.d)) == pytest.approx(float(prior[0]), rel=1e-12)
    for _ in range(3):
        e = torch.randn(problem.d, generator=generator, dtype=torch.float64)
        h = 1e-3
        slope = (shifted_prior(h, e) - shifted_prior(-h, e)) / (2 * h)
        assert abs(slope) < 1e-9 * shifted_prior(0.0, e)
        assert shifted_prior(0.5, e) > shifted_prior(0.0, e)


def test_objective_torques_carry_the_ground_reaction_as_check_does(
    db: MotionDatabase, spec: JobSpec
) -> None:
    """The torques of Equation 6 equal ``lowdim check``'s independent computation (ground
    reaction on the feet after the Ko-Badler split), and in stance they differ from the
    torques of a body hanging from its root."""
    from solver.check import torques_with_ground
    from solver.dynamics import dynamics_layout
    from solver.objective import actuated_torques, evaluate_dynamics, stance_ground

    problem = build_problem(db, spec)
    motion = trajectory(problem, problem.initial)
    dynamics = evaluate_dynamics(problem, motion)
    wrenches = stance_ground(problem, dynamics).wrenches
    ours = actuated_torques(problem, dynamics, wrenches)[0]
    joints = tuple(dynamics_layout(problem.body).joints)[1:]
    single = type(dynamics)(
        root_force=dynamics.root_force[0],
        root_torque=dynamics.root_torque[0],
        joint_force=dynamics.joint_force[0],
        joint_torque=dynamics.joint_torque[0],
        kinematics=type(dynamics.kinematics)(
            joints=dynamics.kinematics.joints,
            **{
                f: getattr(dynamics.kinematics, f)[0]
                for f in (
                    "rotation",
                    "origin",
                    "velocity",
                    "acceleration",
                    "omega",
                    "alpha",
                    "com",
                    "com_velocity",
                    "com_acceleration",
                )
            },
        ),
    )
    single_wrenches = type(wrenches)(
        **{f: getattr(wrenches, f)[0] for f in wrenches.__dataclass_fields__}
    )
    theirs = torques_with_ground(problem.body, single, single_wrenches, joints)
    assert torch.allclose(ours, theirs, atol=1e-8)
    stance = problem.down.any(-1)
    hanging = dynamics.joint_torque[0][:, list(joints)]
    assert float((ours[stance] - hanging[stance]).abs().max()) > 10.0
    assert torch.allclose(ours[~stance], hanging[~stance], atol=1e-9)


def _moved(spec: JobSpec, dx: float) -> JobSpec:
    """The spec with every foot target moved ``dx`` metres along +X: same structure."""
    phases = [
        p.model_copy(
            update={
                "contacts": [
                    c.model_copy(update={"position": (c.position[0] + dx, c.position[1])})
                    if c.position is not None
                    else c
                    for c in p.contacts
                ]
            }
        )
        for p in spec.phases
    ]
    return spec.model_copy(update={"phases": phases, "name": f"moved {dx}"})


def test_a_stack_of_jobs_evaluates_as_each_job_alone(db: MotionDatabase, spec: JobSpec) -> None:
    from solver.problem import stack_problems, structure_key

    moved = _moved(spec, 0.15)
    assert spec.controls.jump_height_m is not None
    higher = spec.controls.model_copy(update={"jump_height_m": spec.controls.jump_height_m + 0.05})
    other = moved.model_copy(update={"controls": higher})  # a per-job height: same structure
    assert structure_key(other) == structure_key(spec)
    alone = [build_problem(db, s) for s in (spec, other)]
    stack = stack_problems(alone)
    assert stack.jobs == 2 and not torch.equal(stack.targets[0], stack.targets[1])
    assert float(stack.jump_height[1] - stack.jump_height[0]) == pytest.approx(0.05)
    generator = torch.Generator().manual_seed(3)
    x = stack.initial + 0.02 * torch.randn(stack.initial.shape, generator=generator)
    together = StageEvaluator(stack, 2).evaluate(x)
    for job, problem in enumerate(alone):
        one = StageEvaluator(problem, 2).evaluate(x[job : job + 1])
        assert torch.allclose(together[2].total[job], one[2].total[0], rtol=1e-12)
        assert torch.allclose(together[3].eq[job], one[3].eq[0], rtol=1e-10, atol=1e-12)
        assert torch.allclose(together[3].ineq[job], one[3].ineq[0], rtol=1e-10, atol=1e-12)
    heavier = spec.model_copy(
        update={"character": spec.character.model_copy(update={"mass_kg": 80.0})}
    )
    with pytest.raises(ValueError, match="one structure"):
        stack_problems([alone[0], build_problem(db, heavier)])
    no_height = spec.model_copy(
        update={"controls": spec.controls.model_copy(update={"jump_height_m": None})}
    )
    assert structure_key(no_height) != structure_key(spec)


def test_a_batched_solve_equals_the_jobs_solved_one_by_one(
    db: MotionDatabase, spec: JobSpec
) -> None:
    """Fixed iteration counts, no time limit in play: the same unknowns to round-off
    (1e-7 after 5 iterations per stage: the stiffness of the probe samples' 1.7 ms
    differences and the pitch bounds' projection amplify the batched reductions' other
    summation order)."""
    from solver.synthesis import solve_batch

    short = spec.model_copy(update={"solver": spec.solver.model_copy(update={"max_iterations": 5})})
    specs = [short, _moved(short, 0.15)]
    problems = [build_problem(db, s) for s in specs]
    seen: set[int] = set()
    together = solve_batch(problems, callback=lambda p: seen.add(p.job))
    assert seen == {0, 1}
    for problem, batched in zip(problems, together, strict=True):
        (alone,) = solve_batch([problem])
        assert [s.iterations for s in batched.stages] == [s.iterations for s in alone.stages]
        gap = float((batched.unknowns - alone.unknowns).abs().max())
        assert gap < 1e-6, gap
        assert batched.stages[-1].status == alone.stages[-1].status == "max_iterations"


def test_cancelling_one_job_of_a_batch_leaves_the_other_running(
    db: MotionDatabase, spec: JobSpec
) -> None:
    from solver.synthesis import solve_batch

    short = spec.model_copy(
        update={"solver": spec.solver.model_copy(update={"max_iterations": 10})}
    )
    problems = [build_problem(db, s) for s in (short, _moved(short, 0.15))]
    results = solve_batch(problems, should_stop=lambda job: job == 0)
    assert [s.status for s in results[0].stages] == ["cancelled"]
    assert [s.status for s in results[1].stages] == ["max_iterations", "max_iterations"]


def test_key_poses_constrain_the_coefficients_at_their_times(
    db: MotionDatabase, spec: JobSpec
) -> None:
    """The key-pose residual is the spline of the coefficients at the key time (SciPy's
    BSpline on the same knots) less the key pose's projection about the mean."""
    from scipy.interpolate import BSpline

    from schemas.spec import KeyPose
    from solver.check import database_poses, resolve_pose
    from solver.constraints import key_pose_constraints
    from solver.problem import split_unknowns
    from solver.spline import UniformBSpline

    keyed = spec.model_copy(update={"key_poses": [KeyPose(clip="13_11", frame=250, time=1.3)]})
    problem = build_problem(db, keyed)
    assert problem.key_poses.shape == (1, 1, problem.skeleton.num_channels)
    generator = torch.Generator().manual_seed(5)
    x = problem.initial + 0.05 * torch.randn(problem.initial.shape, generator=generator)
    residual, names = key_pose_constraints(problem, x)
    assert names == ["key_pose"] * problem.d
    u = split_unknowns(problem, x)
    spline = UniformBSpline(problem.control_points, 0.0, float(problem.times[-1]))
    reference = BSpline(spline.knots, u.coefficients[0].numpy(), spline.degree)(1.3)
    pose = resolve_pose(keyed.key_poses[0], problem.skeleton, database_poses(db), "key")
    index = list(problem.basis.channel_index)
    wanted = (pose[index] - u.mean[0].numpy()) @ problem.basis.B
    assert np.allclose(residual[0].numpy(), reference - wanted, atol=1e-10)
    assert "key_pose" in StageEvaluator(problem, 1).evaluate(x)[3].eq_families


def test_the_knee_swivels_stay_within_their_limits(db: MotionDatabase, spec: JobSpec) -> None:
    """The swivel control points lie within 90 deg either way, so the spline's swivel
    does at every sample (a B-spline stays in its control points' hull); a start pose
    whose knee swivels farther widens its leg's limit to that swivel and 10 deg."""
    from dataclasses import replace

    from solver.problem import (
        MAX_SWIVEL,
        SWIVEL_MARGIN,
        lower_bounds,
        split_unknowns,
        swivel_limits,
        upper_bounds,
    )

    problem = build_problem(db, spec)
    sizes = problem.sizes()
    at = sizes["coefficients"] + sizes["root"]
    block = slice(at, at + sizes["swivel"])
    assert bool((upper_bounds(problem)[block] == MAX_SWIVEL).all())
    assert bool((lower_bounds(problem)[block] == -MAX_SWIVEL).all())
    generator = torch.Generator().manual_seed(3)
    x = problem.initial.clone()
    x[0, block] = MAX_SWIVEL * (2 * torch.rand(sizes["swivel"], generator=generator) - 1)
    x[0, block][::7] = MAX_SWIVEL
    swivel = problem.spline @ split_unknowns(problem, x).swivel[0]  # (S, 2)
    assert float(swivel.abs().max()) <= MAX_SWIVEL + 1e-12
    legs = problem.end_legs.clone()
    legs[0, 0, 1] = math.radians(-120.0)  # the start pose's right knee
    wide = swivel_limits(replace(problem, end_legs=legs))
    assert float(wide[0]) == MAX_SWIVEL
    assert float(wide[1]) == pytest.approx(math.radians(120.0) + SWIVEL_MARGIN)


def test_a_lifted_heel_keeps_the_toe_on_its_target(db: MotionDatabase, spec: JobSpec) -> None:
    """With the heels lifted 20 degrees (the pitch block), wherever IK reaches: the toe
    stays where the flat foot's toe was, the heel rises |toe - heel| sin(20 deg) above
    it, the support centre moves toward the toe, and the heel lift read back from the
    frames (as ``lowdim check`` does) is the 20 degrees."""
    from solver.ground import foot_pitch, heel_lift_support
    from solver.problem import MAX_HEEL_LIFT, lower_bounds, split_unknowns, upper_bounds

    problem = build_problem(db, spec)
    sizes = problem.sizes()
    free = sizes["coefficients"] + sizes["root"]  # then the swivels, then the heel lifts
    assert float(lower_bounds(problem)[-sizes["pitch"] :].min()) == 0.0
    assert bool(torch.isinf(lower_bounds(problem)[:free]).all())
    assert bool((upper_bounds(problem)[-sizes["pitch"] :] == MAX_HEEL_LIFT).all())
    assert bool(torch.isinf(upper_bounds(problem)[:free]).all())
    assert bool((problem.initial <= upper_bounds(problem)).all())
    lifted = problem.initial.clone()
    lifted[0, -sizes["pitch"] :] = math.radians(20.0)
    twenty = torch.tensor(math.radians(20.0), dtype=torch.float64)
    assert torch.allclose(split_unknowns(problem, lifted).pitch, twenty)
    flat_fk = forward_kinematics(problem.skeleton, trajectory(problem, problem.initial).q[0])
    motion = trajectory(problem, lifted)
    fk = forward_kinematics(problem.skeleton, motion.q[0])
    checked = 0
    for side, foot in enumerate(problem.feet):
        ok = problem.down[:, side] & (motion.reach_violation[0, :, side] == 0)
        ok &= trajectory(problem, problem.initial).reach_violation[0, :, side] == 0
        R, R0 = fk.rotation[:, foot.joint], flat_fk.rotation[:, foot.joint]
        toe = fk.position[:, foot.joint] + R @ torch.tensor(foot.toe)
        toe_flat = flat_fk.position[:, foot.joint] + R0 @ torch.tensor(foot.toe)
        heel = fk.position[:, foot.joint] + R @ torch.tensor(foot.heel)
        assert torch.allclose(toe[ok], toe_flat[ok], atol=5e-5)
        rise = float(np.linalg.norm(foot.toe - foot.heel)) * math.sin(math.radians(20.0))
        assert torch.allclose(
            heel[ok, 1] - toe[ok, 1], torch.full_like(heel[ok, 1], rise), atol=5e-5
        )
        checked += int(ok.sum())
        rows = [f.joint for f in problem.feet]
        read = foot_pitch(problem.feet, fk.rotation[:, rows])[:, side]
        assert torch.allclose(read[ok], torch.full_like(read[ok], math.radians(20.0)), atol=1e-9)
        centre, corners = heel_lift_support(foot, torch.tensor([0.0, math.radians(20.0)]))
        assert np.allclose(centre[0].numpy(), foot.centre)
        assert np.allclose(corners[0].numpy(), foot.polygon)
        forward = (foot.toe - foot.heel) / np.linalg.norm(foot.toe - foot.heel)
        assert float((centre[1].numpy() - foot.centre) @ forward) > 0.3 * np.linalg.norm(
            foot.toe - foot.heel
        )
    assert checked > 10


def test_quasi_newton_memory_is_one_pair_per_unknown_unless_set(
    db: MotionDatabase, spec: JobSpec
) -> None:
    problem = build_problem(db, spec)
    unknowns = problem.initial.shape[1]
    assert quasi_newton_memory(problem) == unknowns
    newton = spec.model_copy(
        update={"solver": spec.solver.model_copy(update={"inner_solver": "newton-cg"})}
    )
    assert quasi_newton_memory(build_problem(db, newton)) == OptimizerOptions().memory
    fixed = spec.model_copy(update={"solver": spec.solver.model_copy(update={"memory": 7})})
    assert quasi_newton_memory(build_problem(db, fixed)) == 7


def test_the_spec_steers_the_optimizer(db: MotionDatabase, spec: JobSpec) -> None:
    solver = spec.solver.model_copy(
        update={
            "max_iterations": 123,
            "feasibility_tolerance": 2e-5,
            "optimality_tolerance": 3e-4,
            "penalty_per_row": True,
            "memory": 9,
            "inner_solver": "gauss-newton-cg",
            "max_cg_iterations": 7,
        }
    )
    options = stage_options(build_problem(db, spec.model_copy(update={"solver": solver})))
    assert (options.max_iterations, options.memory, options.max_cg_iterations) == (123, 9, 7)
    assert (options.tolerance_feasibility, options.tolerance_stationarity) == (2e-5, 3e-4)
    assert options.penalty_per_row and options.inner_solver == "gauss-newton-cg"
    assert not stage_options(build_problem(db, spec)).penalty_per_row
