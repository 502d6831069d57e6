"""The de Leva body model, the feet, the ground-wrench split and the MJCF command."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from service.cli import app
from service.config import get_settings
from solver.body import DE_LEVA, TOE_SHARE, build_body
from solver.database import MotionDatabase
from solver.dynamics import inverse_dynamics, momentum
from solver.ground import foot_geometry, split_ground_wrench
from solver.kinematics import forward_kinematics

CONVENTION_CLIPS = {
    "cgspeed-daz": "13_11",
    "cmu-asf-bvh": "16_01",
    "cmu-31": "91_46",
    "deepmimic-humanoid3d": "49_04",
}


@pytest.fixture(scope="module")
def db(mocap_dir, tmp_path_factory) -> MotionDatabase:
    return MotionDatabase(mocap_dir, cache_dir=tmp_path_factory.mktemp("cache"))


def test_de_leva_mass_fractions_sum_to_one() -> None:
    limbs = ("upper_arm", "forearm", "hand", "thigh", "shank", "foot")
    trunk = ("upper_trunk", "middle_trunk", "lower_trunk")
    total = (
        DE_LEVA["head"].mass
        + sum(DE_LEVA[k].mass for k in trunk)
        + 2 * sum(DE_LEVA[k].mass for k in limbs)
    )
    assert total == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("convention", list(CONVENTION_CLIPS))
def test_body_of_each_convention(db: MotionDatabase, convention: str) -> None:
    skeleton = db.load(CONVENTION_CLIPS[convention]).skeleton
    body = build_body(skeleton, convention, total_mass=80.0)
    assert body.total_mass == pytest.approx(80.0, abs=1e-9)
    thighs = [
        j
        for j, n in enumerate(skeleton.names)
        if n
        in ("lThigh", "rThigh", "lfemur", "rfemur", "LeftHip", "RightHip", "left_hip", "right_hip")
    ]
    assert body.mass[thighs[0]] == pytest.approx(80.0 * 0.1416)
    for j in np.flatnonzero(body.mass > 0):
        moments = np.linalg.eigvalsh(body.inertia[j])
        assert moments.min() > 0
        assert moments[0] + moments[1] >= moments[2] - 1e-12  # a real rigid body
    pose = forward_kinematics(skeleton, torch.zeros(skeleton.num_channels, dtype=torch.float64))
    com = ((pose.position.numpy() + body.com) * body.mass[:, None]).sum(0) / body.total_mass
    # Standing at rest the centre of mass is near the navel: above the hips, below the chest.
    hips = pose.position[thighs].mean(0).numpy()
    assert abs(com[0]) < 0.02
    assert hips[1] - 0.15 < com[1] < hips[1] + 0.3


def test_toes_take_their_share_of_the_foot(db: MotionDatabase) -> None:
    skeleton = db.load("16_01").skeleton
    body = build_body(skeleton, "cmu-asf-bvh")
    foot, toes = body.mass[skeleton.index("lfoot")], body.mass[skeleton.index("ltoes")]
    assert toes / (foot + toes) == pytest.approx(TOE_SHARE)


def test_every_clip_gets_a_body(db: MotionDatabase) -> None:
    for record in db.index():
        body = build_body(db.load(record.id).skeleton, record.convention)
        assert body.total_mass == pytest.approx(70.0)


def test_bad_arguments(db: MotionDatabase) -> None:
    skeleton = db.load("16_01").skeleton
    with pytest.raises(ValueError, match="total_mass"):
        build_body(skeleton, "cmu-asf-bvh", total_mass=-1.0)
    with pytest.raises(ValueError, match="no body layout"):
        build_body(skeleton, "klingon")
    with pytest.raises(ValueError, match="lacks a joint"):
        build_body(skeleton, "cmu-31")


@pytest.mark.parametrize("convention", list(CONVENTION_CLIPS))
def test_feet_geometry(db: MotionDatabase, convention: str) -> None:
    skeleton = db.load(CONVENTION_CLIPS[convention]).skeleton
    for foot in foot_geometry(skeleton):
        assert foot.heel[2] < 0 < foot.toe[2]  # heel behind the ankle, toe ahead (+Z)
        assert foot.heel[1] < 0 and foot.toe[1] < 0  # the sole is below the ankle
        length = np.linalg.norm((foot.toe - foot.heel)[[0, 2]])
        # The figures' feet end short of a real toe tip (0.15-0.23 m heel to tip here).
        assert 0.12 < length < 0.35
        lo, hi = foot.polygon.min(0), foot.polygon.max(0)
        assert np.all(lo[[0, 2]] <= foot.centre[[0, 2]]) and np.all(
            foot.centre[[0, 2]] <= hi[[0, 2]]
        )


def reassemble(w, about: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    force = w.force.sum(-2)
    vertical = torch.zeros_like(w.force)
    vertical[..., 1] = w.moment
    torque = (torch.cross(w.cop - about[..., None, :], w.force, dim=-1) + vertical).sum(-2)
    return force, torque


def test_split_reproduces_the_ground_wrench() -> None:
    gen = torch.Generator().manual_seed(0)
    n = 64
    force = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 50 + torch.tensor(
        [0.0, 700.0, 0.0]
    )
    torque = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 40
    about = torch.randn(n, 3, generator=gen, dtype=torch.float64) + torch.tensor([0.0, 1.0, 0.0])
    com = about + 0.1 * torch.randn(n, 3, generator=gen, dtype=torch.float64)
    centres = torch.randn(n, 2, 3, generator=gen, dtype=torch.float64) * 0.3
    down = torch.rand(n, 2, generator=gen) < 0.8
    down[:, 0] |= ~down[:, 1]
    w = split_ground_wrench(force, torque, about, com, centres, down)
    assert torch.allclose(w.share.sum(-1), torch.ones(n, dtype=torch.float64))
    assert bool((w.share[~down] == 0).all())
    f, t = reassemble(w, about)
    assert torch.allclose(f, force, atol=1e-9) and torch.allclose(t, torque, atol=1e-8)
    assert torch.allclose(w.cop[..., 1], torch.zeros(n, 2, dtype=torch.float64))
    on_ground = centres.clone()
    on_ground[..., 1] = 0.0
    offset = w.force[..., 1, None] * (w.cop - on_ground)
    assert torch.allclose(w.pressure_moment[down], offset[down], atol=1e-9)


def test_symmetric_stance_shares_equally_and_friction_ratio() -> None:
    com = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    centres = torch.tensor([[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0]], dtype=torch.float64)
    force = torch.tensor([30.0, 600.0, 0.0], dtype=torch.float64)
    torque = torch.cross(torch.zeros(3, dtype=torch.float64) - com, force, dim=-1)
    w = split_ground_wrench(force, torque, com, com, centres, torch.tensor([True, True]))
    assert torch.allclose(w.share, torch.tensor([0.5, 0.5], dtype=torch.float64))
    assert torch.allclose(w.friction_ratio, torch.full((2,), 30.0 / 600.0, dtype=torch.float64))
    near = torch.tensor([0.08, 1.0, 0.0], dtype=torch.float64)
    w = split_ground_wrench(force, torque, near, near, centres, torch.tensor([True, True]))
    assert float(w.share[0]) > 0.85  # the nearer foot carries more


def test_standing_clip_cop_lies_under_the_feet(db: MotionDatabase) -> None:
    """First frame of a jump clip, held still: the ground wrench split between the feet
    puts each centre of pressure within a few centimetres of its foot."""
    motion = db.load("13_11")
    body = build_body(motion.skeleton, "cgspeed-daz")
    q = motion.channels_tensor()[10:11]
    zero = torch.zeros_like(q)
    result = inverse_dynamics(body, q, zero, zero)
    k = result.kinematics
    feet = foot_geometry(motion.skeleton)
    rows = [k.joints.index(f.joint) for f in feet]
    centres = torch.stack(
        [
            k.origin[:, r] + k.rotation[:, r] @ torch.tensor(f.centre)
            for r, f in zip(rows, feet, strict=True)
        ],
        dim=-2,
    )
    ground = float(centres[..., 1].min())
    w = split_ground_wrench(
        result.root_force,
        result.root_torque,
        k.origin[:, 0],
        momentum(body, k).com,
        centres,
        torch.tensor([[True, True]]),
        ground_height=ground,
    )
    assert float(w.force[..., 1].sum()) == pytest.approx(70 * 9.81)
    horizontal = (w.cop - centres)[..., [0, 2]].norm(dim=-1)
    assert float(horizontal.max()) < 0.2


def test_body_mjcf_command(
    mocap_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("LOWDIM_MOCAP_DIR", str(mocap_dir))
    monkeypatch.setenv("LOWDIM_CACHE_DIR", str(tmp_path / "cache"))
    get_settings.cache_clear()
    out = tmp_path / "body.xml"
    result = CliRunner().invoke(app, ["body", "mjcf", "13_11", "--mass", "65", "-o", str(out)])
    get_settings.cache_clear()
    assert result.exit_code == 0, result.output
    model = mujoco.MjModel.from_xml_path(str(out))
    assert model.body_mass.sum() == pytest.approx(65.0, abs=1e-9)
    assert model.nv == 6 + 3 * 20  # free root + 20 joints with mass in their subtree
    bad = CliRunner().invoke(app, ["body", "mjcf", "nope", "-o", str(out)])
    assert bad.exit_code == 1 and "no clip" in bad.output
