"""The controller's QP through daqp's C solver (`app.qp_direct`) is its QP through `daqp.solve`.

The step's common path is one compiled call: daqp's C solver, then the report on its Δq and
multipliers (`step_kernels.solve_and_report`). The rare paths (daqp failed, contradictory
safety rows, a fallback) keep `daqp.solve`. Two controllers built alike, one forced onto
`daqp.solve` throughout, must give the same step results to the bit, on every shipped exercise
and on fixture sets that contradict themselves (soft, and hard).
"""

import math
import os

import mujoco
import numpy as np
import pytest

from app import qp_direct, step_kernels
from app.controller import Controller, StepResult
from app.exercise import list_exercises
from app.fixtures import LineFixture, PlaneFixture
from app.model import TIP_SITE, load_model
from app.session import Session

Q_WORK = np.array([0.0679, -1.4962, 2.0572, -2.1318, -1.5708, 0.0679])


def _same(direct: StepResult, wrapped: StepResult) -> None:
    np.testing.assert_array_equal(direct.dq, wrapped.dq)
    assert direct.dq is not wrapped.dq
    for field in ("status", "active", "yielded", "iterations"):
        assert getattr(direct, field) == getattr(wrapped, field), field
    assert dict(direct.shortfalls) == dict(wrapped.shortfalls)
    assert dict(direct.errors) == dict(wrapped.errors)


def _wrapped_twin(session: Session) -> Controller:
    """A controller like the session's, on `daqp.solve` (its fixtures are the same objects)."""
    twin = Controller(
        session.controller.model, params=session.controller.params, fixtures=session.fixtures
    )
    twin._qp = None
    return twin


def test_this_daqp_takes_the_direct_path() -> None:
    assert qp_direct.AVAILABLE, qp_direct.UNAVAILABLE_REASON
    assert Controller(load_model())._qp is not None


@pytest.mark.parametrize("name", list_exercises())
def test_every_exercise_steps_alike_on_both_paths(name: str) -> None:
    """The session's own closed loop drives the direct controller; at every cycle the twin
    on daqp.solve is stepped on the same inputs and must agree."""
    session = Session.load(name)
    twin = _wrapped_twin(session)
    controller = session.controller
    original = controller.step
    seen: list[str] = []

    def checked(*args: object) -> StepResult:
        direct = original(*args)  # type: ignore[arg-type]
        _same(direct, twin.step(*args))  # type: ignore[arg-type]
        seen.append(direct.status)
        return direct

    controller.step = checked  # type: ignore[method-assign]
    session.run(min(session.duration, 1.5))
    assert len(seen) > 100


def test_contradictory_fixtures_step_alike() -> None:
    """Soft rows that contradict (two lines 2 mm apart: relaxed), and hard safety rows that
    contradict (two planes facing each other 2 mm apart: daqp fails, the two-stage path)."""
    model = load_model()
    data = mujoco.MjData(model)
    data.qpos[:] = Q_WORK
    mujoco.mj_kinematics(model, data)
    p = data.site(TIP_SITE).xpos.copy()
    wxyz = np.zeros(4)
    mujoco.mju_mat2Quat(wxyz, data.site(TIP_SITE).xmat)
    cases = {
        "soft": [
            LineFixture("a", TIP_SITE, point=p, direction=[0, 1, 0], eps=1e-4),
            LineFixture("b", TIP_SITE, point=p + [0.002, 0, 0], direction=[0, 1, 0], eps=1e-4),
        ],
        "hard": [
            PlaneFixture("floor", TIP_SITE, point=p + [0, 0, 0.001], normal=[0, 0, 1]),
            PlaneFixture("ceiling", TIP_SITE, point=p - [0, 0, 0.001], normal=[0, 0, -1]),
            LineFixture("guide", TIP_SITE, point=p, direction=[0, 1, 0], eps=1e-4),
        ],
    }
    statuses = set()
    for fixtures in cases.values():
        direct, wrapped = Controller(model, fixtures=fixtures), Controller(model, fixtures=fixtures)
        wrapped._qp = None
        for k in range(5):
            target = p + np.array([0.003, 0.01 * k, -0.002])
            results = [c.step(Q_WORK, target, wxyz, None, np.zeros(6)) for c in (direct, wrapped)]
            _same(*results)
            assert math.isfinite(sum(results[0].dq.tolist()))
            statuses.add(results[0].status)
    assert "relaxed" in statuses


def test_rho_soft_changed_live_reaches_the_c_settings() -> None:
    session = Session.load("stratus_line")
    twin = _wrapped_twin(session)
    session.run(0.2)
    session.controller.params.rho_soft = 1e-2  # softer: the rows give way more
    state = session.state()
    args = (state.q, session.handle.position + [0.004, 0, 0], session.handle.wxyz)
    _same(session.controller.step(*args), twin.step(*args))
    assert session.controller._qp is not None
    assert session.controller._qp.settings[0]["rho_soft"] == 1e-2


def test_the_fused_kernels_cache_goes_stale_with_qp_direct() -> None:
    """numba checks a cached kernel against its own file only; `solve_and_report` has
    `qp_direct.quadprog` compiled into it, so its cache index is stamped with qp_direct.py's
    (mtime, size) too, and an index saved under another qp_direct.py is not loaded."""
    cache_file = step_kernels.solve_and_report._cache._cache_file
    own, dependency = cache_file._source_stamp
    stat = os.stat(qp_direct.__file__)
    assert dependency == (stat.st_mtime, stat.st_size)
    step_kernels.warm_up()  # saved (or loaded) under the current stamps
    assert cache_file._load_index()  # what this process would load
    try:
        cache_file._source_stamp = (own, (stat.st_mtime + 1.0, stat.st_size))  # an edit
        assert cache_file._load_index() == {}  # stale: compiled anew
    finally:
        cache_file._source_stamp = (own, dependency)
