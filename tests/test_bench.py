"""``taskprio bench``: every row and field on a quick run (tiny tick counts), the backends that
answered, the ``+limits`` and ``+hard limits`` twins, the collision row, and the peers' limits
exactly in the rows with limits (the same gain, bounds, pairs and distances as ours)."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from taskprio.bench import Row, main, run
from taskprio.bench.scenarios import (
    COLLISION_D_INFLUENCE,
    COLLISION_D_SAFE,
    HARD_LIMIT_GAIN,
    HARD_LIMITS_SUFFIX,
    LIMITS_SUFFIX,
    humanoid,
    panda,
)
from taskprio.jit import HAVE_NUMBA
from taskprio.tasks import JointVelocityLimits

REQUIRED = {"name", "median_us", "p90_us", "peer", "peer_median_us", "speedup"}
ADDED = {"backend", "handed_over_fraction", "torque_over_velocity"}
VELOCITY = (
    "panda pose>posture",
    "panda pose>elbow>posture",
    "talos lfoot>rfoot>com>posture",
    "g1 lfoot>rfoot>com>posture",
    "snake7 3 levels",
    "snake14 3 levels",
)
TORQUE = ("panda torque osc+posture", "panda torque 4 levels", "talos fixed torque 4 levels")
HARD = VELOCITY[:4]
COLLISION = "panda collision"


@pytest.fixture(scope="module")
def quick() -> tuple[list[Row], dict[str, float]]:
    pytest.importorskip("pink")
    pytest.importorskip("mink")
    return run(quick=True, ticks=2)


def test_every_row_and_its_limits_twin(quick: tuple[list[Row], dict[str, float]]) -> None:
    rows, memory = quick
    got = {(r.name, r.peer) for r in rows}
    want = {(n + s, p) for n in VELOCITY for s in ("", LIMITS_SUFFIX) for p in ("pink", "mink")}
    want |= {(n + HARD_LIMITS_SUFFIX, p) for n in HARD for p in ("pink", "mink")}
    want |= {(COLLISION, p) for p in ("pink", "mink")}
    want |= {(n + s, "none") for n in TORQUE for s in ("", LIMITS_SUFFIX)}
    assert got == want and len(rows) == len(want)
    assert memory["peak_rss_mib"] > 0


def test_fields_and_backends(quick: tuple[list[Row], dict[str, float]]) -> None:
    rows, _ = quick
    for r in rows:
        js = r.as_json()
        assert REQUIRED | ADDED <= set(js) and "peer_limits" not in js
        json.dumps(js)  # serialisable
        assert r.median_us > 0 and r.p90_us >= r.median_us
        bounded = r.name.endswith(HARD_LIMITS_SUFFIX) or r.name == COLLISION
        if bounded:  # a strict hierarchy with inequalities, by the HQP's fast path
            assert r.backend == "hqp:active-set" and r.ref_backend.startswith("hqp:")
        else:
            assert r.backend == ("compiled" if HAVE_NUMBA else "reference")
            assert r.ref_backend == "reference"
        assert 0.0 <= r.handed_over_fraction <= 1.0
        assert r.ref_max_diff < 1e-9  # the shipped stack computes what the reference does
        assert r.limits == (r.name.endswith(LIMITS_SUFFIX) or r.name.endswith(HARD_LIMITS_SUFFIX))
        if r.level == "torque":
            assert r.peer == "none" and r.speedup is None
            assert r.velocity_median_us is not None and r.velocity_median_us > 0
            assert r.torque_over_velocity == pytest.approx(r.median_us / r.velocity_median_us)
        else:
            assert r.peer_status == "ok", r.peer_status
            assert r.peer_median_us is not None and r.peer_median_us > 0
            assert r.speedup == pytest.approx(r.peer_median_us / r.median_us)
            assert r.torque_over_velocity is None


def test_peers_have_limits_exactly_in_limits_rows(
    quick: tuple[list[Row], dict[str, float]],
) -> None:
    import mink
    import pink.limits

    kinds = {"pink": pink.limits.ConfigurationLimit, "mink": mink.ConfigurationLimit}
    for r in rows_of(quick, "velocity"):
        if r.name.endswith(HARD_LIMITS_SUFFIX) or r.name == COLLISION:
            continue  # test_peers_have_the_same_hard_limits, test_collision_row_pairs
        if r.limits:
            assert r.guarded_dofs > 0
            assert len(r.peer_limits) == 1 and isinstance(r.peer_limits[0], kinds[r.peer])
            # the peer bounds the joints our joint-limit level guards
            assert len(r.peer_limits[0].indices) == r.guarded_dofs == r.peer_limited_dofs
        else:
            assert r.peer_limits == () and r.peer_limited_dofs == 0 and r.guarded_dofs == 0


def test_peers_have_the_same_hard_limits(quick: tuple[list[Row], dict[str, float]]) -> None:
    """Configuration limits at our gain, velocity limits with our bounds, on our joints."""
    import mink
    import pink.limits

    robots = {n: (panda(n == HARD[1]) if n in HARD[:2] else humanoid(n.split()[0])) for n in HARD}
    rows = [r for r in rows_of(quick, "velocity") if r.name.endswith(HARD_LIMITS_SUFFIX)]
    assert {r.name for r in rows} == {n + HARD_LIMITS_SUFFIX for n in HARD}
    for r in rows:
        robot = robots[r.name.removesuffix(HARD_LIMITS_SUFFIX)].robot
        robot.update(robot.neutral())
        _, _, v_max = JointVelocityLimits(robot).bounds(robot, dt=1e-3)
        config, velocity = r.peer_limits
        assert r.guarded_dofs == len(config.indices) > 0
        assert r.peer_limited_dofs == len(config.indices) + len(velocity.indices)
        if r.peer == "pink":
            assert isinstance(config, pink.limits.ConfigurationLimit)
            assert isinstance(velocity, pink.limits.VelocityLimit)
            assert config.config_limit_gain == HARD_LIMIT_GAIN
            peer_max = velocity.velocity_limit[velocity.indices]
        else:
            assert isinstance(config, mink.ConfigurationLimit)
            assert isinstance(velocity, mink.VelocityLimit)
            assert config.gain == HARD_LIMIT_GAIN
            peer_max = velocity.limit
        np.testing.assert_allclose(np.sort(peer_max), np.sort(v_max))


def test_collision_row_pairs(quick: tuple[list[Row], dict[str, float]]) -> None:
    """mink's collision limit and pink's barrier on our 3 pairs, with our distances."""
    import mink
    from pink.barriers import SelfCollisionBarrier

    rows = [r for r in rows_of(quick, "velocity") if r.name == COLLISION]
    assert {r.peer for r in rows} == {"pink", "mink"}
    for r in rows:
        (limit,) = r.peer_limits
        assert r.guarded_dofs == 0 and r.peer_limited_dofs == 0
        if r.peer == "pink":
            assert isinstance(limit, SelfCollisionBarrier)
            assert limit.dim == 3 and limit.d_min == COLLISION_D_SAFE
        else:
            assert isinstance(limit, mink.CollisionAvoidanceLimit)
            assert len(limit.geom_id_pairs) == 3
            assert limit.minimum_distance_from_collisions == COLLISION_D_SAFE
            assert limit.collision_detection_distance == COLLISION_D_INFLUENCE


def rows_of(quick: tuple[list[Row], dict[str, float]], level: str) -> list[Row]:
    return [r for r in quick[0] if r.level == level]


def test_cli_json_and_table_without_peers(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    for name in ("pink", "mink"):
        monkeypatch.setitem(sys.modules, name, None)  # find_spec then reports it missing
    assert main(["--quick", "--json", "--ticks", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {r["name"] for r in out["rows"]} >= {n + LIMITS_SUFFIX for n in VELOCITY + TORQUE}
    for r in out["rows"]:
        assert REQUIRED | ADDED <= set(r)
        assert r["peer_median_us"] is None and r["speedup"] is None
        if r["level"] == "velocity":
            assert "not installed" in r["peer_status"]
    with pytest.raises(SystemExit):
        main(["--ticks", "0"])
