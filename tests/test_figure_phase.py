"""The partner's lead and impedance fitted on the known figure (issue 19, FigurePhase).

A partner whose hand is the music's figure shifted in time by ``tau`` (and scaled, and offset),
holding the handle through a stiffness and a damping, measured through a force that lags by the
sensor delay: the estimated lead converges to ``tau`` with the right sign, the stiffness to the
partner's, whether the robot follows behind the partner or runs ahead of one who resists; the
estimates are equivariant under a time shift and invariant under a rigid motion and a mirror of
the world. The closed loop (the whole controller, MPC mode) is checked on the scenario's
partner with its lead drawn, on several figures and headings.
"""

import math

import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from dancempc import config as cfg
from dancempc.following import FigurePhase, ImpedanceEstimator
from dancempc.reference import build_reference
from tests.conftest import REPO

DT = 0.02
DELAY_S = 0.12
FIGURES = (("CCL", "CCR"), ("RT", "CCL"), ("NT", "RT"), ("CCR", "NT"))
"""Routines with turns: a figure that curves tells the timing by its shape (a straight walk at
constant speed has no timing to find)."""


def _reference(routine, step_s=4.0):
    spec = {"routine": [{"step": s, "duration_s": step_s} for s in routine]}
    return build_reference(cfg.ReferenceConfig.model_validate(spec))


def _world(phi, offset, mirror):
    """``x -> M x + offset``: a rotation by ``phi``, after a mirror y -> -y if ``mirror``."""
    c, s = math.cos(phi), math.sin(phi)
    m = np.array([[c, -s], [s, c]]) @ (np.diag([1.0, -1.0]) if mirror else np.eye(2))
    return m, np.asarray(offset, dtype=float)


def moved_phase(ref, m, b):
    """A :class:`FigurePhase` on the reference ``ref`` in the world moved by ``(m, b)``
    (:func:`_world`), sensed ``DELAY_S`` late."""
    return FigurePhase(
        lambda t: ref.pose(t)[:, :2] @ m.T + b,
        lambda t: ref.velocity(t)[:, :2] @ m.T,
        ref.duration_s,
        DT,
        DELAY_S,
    )


def _run(
    ref,
    tau,
    ahead,
    k,
    d,
    scale=1.1,
    phi=0.0,
    offset=(0.0, 0.0),
    mirror=False,
    noise_n=0.5,
    seed=0,
    robot_scale=1.0,
    estimator=None,
    admittance=None,
):
    """The partner's hand on the figure ``tau`` ahead of the music (scaled by ``scale`` about the
    start), the robot on the figure ``ahead`` s ahead of the music (scaled by ``robot_scale``):
    ``ahead < tau`` a robot that follows behind, ``ahead > tau`` one that runs ahead of a partner
    who resists. The force ``K (p_h - p) + D (v_h - v)`` reaches the estimator ``DELAY_S`` late,
    with white noise. Everything in a world moved by ``_world``. Rows (t, lead, K, D, the
    Kalman estimate's K if ``estimator``)."""
    m, b = _world(phi, offset, mirror)
    o = ref.start_pose[:2]
    ph = moved_phase(ref, m, b)
    rng = np.random.default_rng(seed)
    n_delay = round(DELAY_S / DT)
    forces = []
    out = []
    p, v = o.copy(), np.zeros(2)
    for i in range(round(ref.duration_s / DT)):
        t = i * DT
        p_h = o + scale * (ref.pose(t + tau)[:2] - o)
        v_h = scale * ref.velocity(t + tau)[:2]
        if admittance is None:
            p = o + robot_scale * (ref.pose(t + ahead)[:2] - o)
            v = robot_scale * ref.velocity(t + ahead)[:2]
        forces.append(k * (p_h - p) + d * (v_h - v))
        f = forces[max(i - n_delay, 0)] + rng.normal(0.0, noise_n, 2)
        ph.step(t, m @ f, m @ p + b, m @ v)
        k_kalman = math.nan
        if estimator is not None:
            k_kalman = estimator.step(m @ f, m @ p + b, m @ v, DT).stiffness_n_per_m
        fit = ph.last_fit
        kd = (fit.stiffness_n_per_m, fit.damping_ns_per_m) if fit else (0.0, 0.0)
        out.append((t, ph.lead_s, *kd, k_kalman))
        if admittance is not None:
            # the robot: the music's figure ``ahead`` s ahead plus what the sensed force asks
            # of an admittance of damping ``admittance`` [N s/m]
            v = ref.velocity(t + DT + ahead)[:2] + f / admittance
            p = p + v * DT
    return np.array(out)


def _settled(rows, ref):
    """The ticks after the 2 s window filled, while the figure moves."""
    return (rows[:, 0] >= 3.0) & (rows[:, 0] <= ref.duration_s - 0.5)


@settings(
    max_examples=25,
    deadline=None,
    derandomize=True,  # the same draws on every machine and run
    phases=(Phase.explicit, Phase.generate),
)
@given(
    tau=st.floats(min_value=-0.5, max_value=0.5),
    figure=st.sampled_from(FIGURES),
    gap=st.floats(min_value=-0.4, max_value=0.4).filter(lambda g: abs(g) >= 0.2),
    log_k=st.floats(min_value=math.log(100.0), max_value=math.log(1000.0)),
    d=st.floats(min_value=5.0, max_value=60.0),
    scale=st.floats(min_value=0.8, max_value=1.25),
    phi=st.floats(min_value=-math.pi, max_value=math.pi),
    seed=st.integers(0, 2**16),
)
def test_the_lead_and_the_stiffness_converge_for_a_partner_ahead_or_behind(
    tau, figure, gap, log_k, d, scale, phi, seed
):
    """The excitation a dance gives: the robot walks the music's figure read ``gap`` =
    0.2-0.4 s ahead of or behind the partner's timing, plus what the sensed force asks of an
    admittance (damping max(60, K / 2) N s/m, as the scenarios' variable admittance), so it
    runs ahead of a partner who then resists, or follows one who leads (a robot already on the
    partner's path in time feels no force that tells their timing: nothing to find). Any lead
    tau in +-0.5 s, figures with turns, any heading, a figure 0.8-1.25 times the music's,
    100-1000 N/m, 5-60 N s/m, 0.5 N of force noise, the force 0.12 s late. Once the window is
    full: the median lead within 0.1 s of tau, so of its sign beyond 0.1 s (typically within
    0.01 s). Softer partners are not covered: at 50 N/m on a 20 % smaller figure draws were
    found 0.10-0.2 s off (their force says little; `soft` in closed loop: 0.30 s lag), and a
    stiff one (1210 N/m, 50 N s/m, a 20 % smaller figure, the robot only 0.15 s from their
    timing, so an admittance of 605 N s/m that hardly moves it) 0.42 s off. 70 %
    of the fits within 0.15 s; the median stiffness within 50 % of the interval between the
    partner's and the prior's 150 N/m (a partner who follows the robot closely says little
    about their stiffness and the weak prior pulls; typically within 5 % of the truth)."""
    ref = _reference(figure)
    k = math.exp(log_k)
    rows = _run(
        ref, tau, tau + gap, k, d, scale=scale, phi=phi, seed=seed, admittance=max(60.0, 0.5 * k)
    )
    s = _settled(rows, ref)
    lead = rows[s, 1]
    assert abs(float(np.median(lead)) - tau) <= 0.1, (np.median(lead), tau)
    assert np.mean(np.abs(lead - tau) <= 0.15) >= 0.7
    k0 = ImpedanceEstimator.PRIOR_STIFFNESS_N_PER_M
    assert 0.5 * min(k, k0) <= float(np.median(rows[s, 2])) <= 1.5 * max(k, k0)


def test_a_robot_that_only_walks_the_figure_leaves_the_lead_unobservable():
    """Why the test above lets the robot answer the force: a robot that walks the figure itself
    (its motion a time-shifted copy of the partner's) gives forces that another lead, scale and
    stiffness explain almost as well (the data fix three Taylor coefficients of four unknowns),
    and the fit is off (RT + CCL, 324 N/m, 0.33 s ahead, the robot 0.47 s ahead: the lead off
    by more than 0.1 s; measured 0.16 s)."""
    ref = _reference(("RT", "CCL"))
    rows = _run(ref, 0.33, 0.47, 324.0, 6.5, scale=1.14, noise_n=0.0)
    s = _settled(rows, ref)
    assert abs(float(np.median(rows[s, 1])) - 0.33) > 0.1


def test_the_kalman_estimate_is_biased_by_a_dance_and_the_figure_fit_is_not():
    """The robot reads the music (an admittance of 75 N s/m on top) while the partner, 150 N/m,
    40 N s/m, on a 10 % larger figure, is 0.3 s behind it and resists (the tune partner
    `behind`), or 0.3 s ahead and pulls. The Kalman filter explains the robot's own motion by
    the partner's drift (its model allows any smooth drift): its median stiffness is more than
    15 % high, 40 % against the partner who resists (measured 239 and 181 N/m: the closed loop's
    symptom, a braking stiffness of 700 N/m on `behind`); the figure fit, whose hand must lie on
    the figure, is within 10 % (153 N/m both)."""
    ref = _reference(("CCL", "CCR"), 5.0)
    for tau in (-0.3, 0.3):
        rows = _run(
            ref,
            tau,
            0.0,
            150.0,
            40.0,
            estimator=ImpedanceEstimator(delay_s=DELAY_S),
            admittance=75.0,
        )
        s = _settled(rows, ref)
        assert abs(float(np.median(rows[s, 2])) / 150.0 - 1.0) <= 0.10, tau
        assert float(np.median(rows[s, 4])) / 150.0 - 1.0 > (0.4 if tau < 0.0 else 0.15), tau


@pytest.mark.parametrize("delta_ticks", [-10, 5, 15])
def test_a_time_shift_of_partner_and_robot_shifts_the_lead_by_as_much(delta_ticks):
    """Partner and robot both ``delta`` later against the music (a whole number of fit periods): the
    lead found at music time t + delta is the one found at t, plus delta (1e-9 s), wherever
    neither run reads the figure outside the routine."""
    ref = _reference(("CCL", "CCR"), 5.0)
    delta = delta_ticks * DT
    a = _run(ref, 0.1, 0.0, 300.0, 20.0, noise_n=0.0)
    b = _run(ref, 0.1 - delta, -delta, 300.0, 20.0, noise_n=0.0)
    # b at tick i sees a's data of tick i - delta_ticks
    lo, hi = 3.0 + abs(delta) + 1.0, ref.duration_s - 2.0
    ia = np.flatnonzero((a[:, 0] >= lo) & (a[:, 0] <= hi))
    ib = ia + delta_ticks
    # the fits run on ticks that are multiples of fit_every: compare where both fitted
    same = (ia % 5 == 0) & (ib % 5 == 0)
    assert np.count_nonzero(same) > 10
    np.testing.assert_allclose(b[ib[same], 1], a[ia[same], 1] - delta, atol=1e-9)
    np.testing.assert_allclose(b[ib[same], 2:], a[ia[same], 2:], rtol=1e-6)


@pytest.mark.parametrize("mirror", [False, True])
def test_the_fit_is_invariant_under_a_rigid_motion_and_a_mirror(mirror):
    """The world rotated, shifted and (or) mirrored, the reference with it: the same leads and
    impedances (1e-6 s, 1e-5 relative: rounding in a shallow minimum), noise included."""
    ref = _reference(("RT", "CCL"))
    a = _run(ref, -0.25, -0.1, 400.0, 30.0, seed=3)
    b = _run(ref, -0.25, -0.1, 400.0, 30.0, phi=2.1, offset=(4.0, -3.0), mirror=mirror, seed=3)
    np.testing.assert_allclose(b[:, 1], a[:, 1], rtol=0.0, atol=1e-6)
    np.testing.assert_allclose(b[:, 2:4], a[:, 2:4], rtol=1e-5, atol=1e-6)


def test_a_partner_who_does_not_move_gives_no_lead_and_the_phase_is_bounded():
    """A partner and a robot that stand still: no fit, the phase stays on the music (exactly);
    a partner 2 s ahead (outside the search): the phase never leaves +-lead_max_s nor changes
    its rate by more than rate_max."""
    ref = _reference(("CCL", "CCR"))
    ph = FigurePhase(ref.pose, ref.velocity, ref.duration_s, DT, DELAY_S, rate_max=0.3)
    o = ref.start_pose[:2]
    for i in range(200):
        s = ph.step(i * DT, np.zeros(2), o, np.zeros(2))
    assert ph.last_fit is None and ph.lead_s == 0.0 and s == pytest.approx(200 * DT, abs=1e-9)
    rows = []
    ph.reset()
    for i in range(round(ref.duration_s / DT)):
        t = i * DT
        f = 150.0 * (ref.pose(t + 2.0)[:2] - ref.pose(t)[:2])
        rows.append((t, ph.step(t, f, ref.pose(t)[:2], ref.velocity(t)[:2]) - (t + DT)))
    r = np.array(rows)
    assert np.max(np.abs(r[:, 1])) <= 1.0 + 1e-12
    assert np.all(np.abs(np.diff(r[:, 1])) <= 0.3 * DT + 1e-9)
    with pytest.raises(ValueError, match="window_s"):
        FigurePhase(ref.pose, ref.velocity, 1.0, DT, window_s=DT)
    with pytest.raises(ValueError, match="fit_every"):
        FigurePhase(ref.pose, ref.velocity, 1.0, DT, fit_every=0)


def _closed_loop(updates):
    """partners/default (150 N/m, 40 N s/m) in MPC mode with the figure phase, ``updates`` on
    top; the figure phase's lead estimate recorded every tick."""
    from dancempc import following, simulate

    leads: list[tuple[float, float]] = []
    step = following.FigurePhase.step

    def recording(self, t_s, *args):
        out = step(self, t_s, *args)
        leads.append((t_s, self.lead_s))
        return out

    base = cfg.load(REPO / "experiments" / "partners" / "default.yaml")
    following.FigurePhase.step = recording  # type: ignore[method-assign]
    try:
        run = simulate.run(
            base.with_updates(
                {
                    "corrector.mode": "mpc",
                    "solver.time_budget_s": 10.0,
                    "intent.following.phase_force": "figure",
                    "intent.following.brake_impedance": "figure",
                    **updates,
                }
            )
        )
    finally:
        following.FigurePhase.step = step  # type: ignore[method-assign]
    return np.array(leads), run


@settings(max_examples=5, deadline=None, derandomize=True, phases=(Phase.explicit, Phase.generate))
@given(
    tau=st.floats(min_value=-0.5, max_value=0.5).filter(lambda x: abs(x) >= 0.15),
    figure=st.sampled_from(FIGURES),
    heading=st.floats(min_value=-math.pi, max_value=math.pi),
    scale=st.floats(min_value=0.85, max_value=1.2),
)
def test_in_closed_loop_the_phase_lags_a_partner_behind_and_leads_one_ahead(
    tau, figure, heading, scale
):
    """The whole controller (MPC mode), the default partner (150 N/m, 40 N s/m) tau ahead of
    the music (0.15-0.5 s either way) on a figure 0.85-1.2 times the music's, two steps with
    turns, any heading: the median lead the figure phase estimates over the moving part is
    within 0.12 s of tau, so of its sign (0.11 s the worst of 10 draws measured, most within
    0.05 s); no stop, a passive port (>= -1 J). The force-integrating phase of the earlier
    design read the reference +0.42 s ahead for a partner 0.3 s behind."""
    from dancempc import metrics

    leads, run = _closed_loop(
        {
            "human.leading.time_shift_s": tau,
            "human.leading.scale": scale,
            "reference.routine": [{"step": s, "duration_s": 4.0} for s in figure],
            "reference.start_pose": [1.0, -2.0, heading],
        }
    )
    moving = (leads[:, 0] >= 2.5) & (leads[:, 0] <= 7.5)
    median = float(np.median(leads[moving, 1]))
    assert abs(median - tau) <= 0.12, (median, tau)
    m = metrics.compute(run)
    assert m["safety_stops"] == 0 and m["port_energy_min_j"] >= -1.0


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        ({"dt_s": 0.0}, "dt_s must be > 0"),
        ({"dt_s": float("nan")}, "dt_s must be > 0"),
        ({"rate_max": 1.0}, r"rate_max must be in \[0, 1\)"),
        ({"rate_max": -0.1}, r"rate_max must be in \[0, 1\)"),
        ({"lead_max_s": -1.0}, "lead_max_s must be >= 0"),
        ({"lead_max_s": float("nan")}, "lead_max_s must be >= 0"),
    ],
)
@pytest.mark.parametrize("which", ["partner", "figure"])
def test_both_phases_refuse_the_same_bad_arguments(bad, match, which):
    """PartnerPhase and FigurePhase share their argument checks (one ValueError naming it)."""
    from dancempc.following import PartnerPhase

    def zeros(t):
        return np.zeros((np.size(t), 3))

    kwargs = {"duration_s": 10.0, "dt_s": 0.02, **bad}
    with pytest.raises(ValueError, match=match):
        if which == "partner":
            PartnerPhase(zeros, **kwargs)
        else:
            FigurePhase(zeros, zeros, **kwargs)
