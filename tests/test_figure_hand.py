"""The partner's hand from the figure fit (issue 19, session 12; ``hand_source: figure``).

The figure fit (:class:`dancempc.following.FigurePhase`) knows the partner's lead ``L``, figure
scale ``sigma`` and offset ``b``, so it knows their hand at any time, ``sigma r(t + L) + b``:
the MPC's interaction-force objective can pull toward the partner's own figure instead of the
impedance estimate's hand ``p + (F_now + D (v - v_h)) / K``, which is as wrong as the Kalman
stiffness (``partners/default``, MPC: that hand is on in 89 of 500 ticks, toggled 37 times by
its error gate, 0.32 m off at the 90th percentile, and moves up to 93 mm in a tick at the 90th
percentile against the partner's 6 mm). Synthetic partners as in tests/test_figure_phase.py.
"""

import math

import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from dancempc import config as cfg
from dancempc.following import FigurePhase
from tests.conftest import REPO
from tests.test_figure_phase import DELAY_S, DT, FIGURES, _reference, _world, moved_phase


def _hands(ref, tau, gap, k, d, scale, phi=0.0, offset=(0.0, 0.0), mirror=False, seed=0,
           partner_offset=(0.0, 0.0), noise_n=0.5):  # fmt: skip
    """The partner ``tau`` ahead of the music on a figure scaled by ``scale`` about the start and
    shifted by ``partner_offset``; the robot on the music's figure ``tau + gap`` ahead plus an
    admittance (max(60, K / 2) N s/m) on the sensed force, 0.12 s late with noise; everything
    in a world moved by ``_world``. Rows (t, |hand - true hand| [m], |velocity error| [m/s],
    hand x, hand y) once the fit has a 1 s window; NaN before."""
    m, b = _world(phi, offset, mirror)
    o = ref.start_pose[:2]
    ph = moved_phase(ref, m, b)
    rng = np.random.default_rng(seed)
    n_delay = round(DELAY_S / DT)
    admittance = max(60.0, 0.5 * k)
    forces, out = [], []
    p, v = o + np.zeros(2), np.zeros(2)
    for i in range(round(ref.duration_s / DT)):
        t = i * DT
        p_h = o + scale * (ref.pose(t + tau)[:2] - o) + np.asarray(partner_offset)
        v_h = scale * ref.velocity(t + tau)[:2]
        forces.append(k * (p_h - p) + d * (v_h - v))
        f = forces[max(i - n_delay, 0)] + rng.normal(0.0, noise_n, 2)
        hand = ph.hand(t, 1.0)
        if hand is None:
            out.append((t, math.nan, math.nan, math.nan, math.nan))
        else:
            out.append(
                (
                    t,
                    float(np.linalg.norm(hand[0] - (m @ p_h + b))),
                    float(np.linalg.norm(hand[1] - m @ v_h)),
                    *hand[0],
                )
            )
        ph.step(t, m @ f, m @ p + b, m @ v)
        v = ref.velocity(t + DT + tau + gap)[:2] + f / admittance
        p = p + v * DT
    return np.array(out)


@settings(
    max_examples=20,
    deadline=None,
    derandomize=True,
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
    partner_offset=st.tuples(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2)),
    seed=st.integers(0, 2**16),
)
def test_the_figure_hand_is_the_partners_hand(
    tau, figure, gap, log_k, d, scale, phi, partner_offset, seed
):
    """The excitation of tests/test_figure_phase.py (the robot 0.2-0.4 s from the partner's
    timing, answering the force through an admittance), any lead in +-0.5 s, figures with
    turns, any heading, scale 0.8-1.25, 100-1000 N/m, 5-60 N s/m, the partner's figure offset
    by up to 0.2 m, 0.5 N of noise: once the fit's window is full, the hand is within 1 cm of
    the partner's (median; 1.5 mm typical, at most 2.2 mm over 30 random draws) and its
    velocity within 1 cm/s."""
    ref = _reference(figure)
    rows = _hands(
        ref, tau, gap, math.exp(log_k), d, scale, phi=phi, seed=seed,
        partner_offset=partner_offset,
    )  # fmt: skip
    settled = (rows[:, 0] >= 3.0) & (rows[:, 0] <= ref.duration_s - 0.5)
    assert np.all(np.isfinite(rows[settled, 1]))
    assert float(np.median(rows[settled, 1])) <= 0.01
    assert float(np.median(rows[settled, 2])) <= 0.01


@pytest.mark.parametrize("mirror", [False, True])
def test_the_figure_hand_moves_with_the_world(mirror):
    """The world rotated, shifted and (or) mirrored, the reference with it: the hand is the same
    hand moved by the same motion (1e-6 m), noise included."""
    ref = _reference(("RT", "CCL"))
    a = _hands(ref, -0.25, 0.2, 400.0, 30.0, 1.1, seed=3)
    b = _hands(ref, -0.25, 0.2, 400.0, 30.0, 1.1, phi=2.1, offset=(4.0, -3.0), mirror=mirror,
               seed=3)  # fmt: skip
    m, shift = _world(2.1, (4.0, -3.0), mirror)
    have = np.isfinite(a[:, 3])
    assert np.count_nonzero(have) > 100
    np.testing.assert_array_equal(np.isfinite(b[:, 3]), have)
    moved = a[have, 3:5] @ m.T + shift
    np.testing.assert_allclose(b[have, 3:5], moved, rtol=0.0, atol=1e-6)


def test_no_figure_hand_before_a_fit_or_on_a_short_window():
    """None before the first fit and while the fit's window is shorter than asked."""
    ref = _reference(("CCL", "CCR"))
    ph = FigurePhase(ref.pose, ref.velocity, ref.duration_s, DT, DELAY_S)
    assert ph.hand(0.0) is None
    o = ref.start_pose[:2]
    for i in range(40):  # 0.8 s: fits on at most 0.68 s of matched samples
        t = i * DT
        f = 150.0 * (ref.pose(t + 0.3)[:2] - ref.pose(t)[:2])
        ph.step(t, f, ref.pose(t)[:2], ref.velocity(t)[:2])
    assert ph.last_fit is not None and ph.last_fit.window_s < 1.0
    assert ph.hand(0.8, 1.0) is None
    assert ph.hand(0.8, 0.0) is not None
    del o


def test_the_figure_hand_needs_the_figure_phase():
    """``hand_source: figure`` without the figure phase (or the Kalman estimate): a clear error
    naming the field and what is allowed."""
    base = cfg.load(REPO / "experiments" / "partners" / "default.yaml")
    with pytest.raises(ValueError, match="hand_source"):
        base.with_updates(
            {
                "intent.following.hand_source": "figure",
                "intent.following.phase_force": "motion",
                "intent.following.brake_impedance": "kalman",
            }
        )
    ok = base.with_updates({"intent.following.hand_source": "figure"})
    assert ok.intent.following.hand_source == "figure"


def _told_hands(monkeypatch, source):
    """partners/default, MPC: the hand the controller tells the MPC each tick (world, None when
    cleared) beside the partner's true hand."""
    from dancempc import simulate
    from dancempc.correctors.mpc import MpcCorrector
    from dancempc.human import LeadingPartner
    from tests.conftest import experiment

    told: list[np.ndarray | None] = []
    poses: list[np.ndarray] = []
    original = MpcCorrector.set_partner

    def recording(self, offset_world, velocity_world=None, stiffness_n_per_m=0.0):
        original(self, offset_world, velocity_world, stiffness_n_per_m)
        told.append(None if self._partner is None else np.array(offset_world[:2], dtype=float))

    monkeypatch.setattr(MpcCorrector, "set_partner", recording)
    config = experiment(
        "partners/default",
        **{
            "corrector.mode": "mpc",
            "solver.time_budget_s": 10.0,
            "intent.following.hand_source": source,
        },
    )
    run = simulate.run(config)
    partner = LeadingPartner(run.config.human.leading, run.reference, [])
    n = len(told)
    poses = np.c_[run["x_m"], run["y_m"]][:n]
    truth = np.array([partner.intended_position(t) for t in run["t_s"][:n]])
    hands = np.array(
        [poses[i] + o if o is not None else [math.nan] * 2 for i, o in enumerate(told)]
    )
    return hands, truth


def test_in_closed_loop_the_mpc_is_told_the_partners_figure(monkeypatch):
    """partners/default (a TUNE scenario), MPC, after the first 1.5 s: with ``hand_source:
    figure`` the hand told the MPC is on in >= 90 % of the ticks (100 % measured), within 4 cm
    of the partner's (median; 1.9 cm, 90th percentile 3.3 cm measured) and moves at most 2 cm
    in a tick at the 90th percentile (7.7 mm; the partner's own step is 6.5 mm). The impedance
    estimate's hand (``kalman``) is on in fewer than a third of the ticks (18 %: its error gate)
    and its 90th-percentile error is more than twice the figure's (21 cm measured)."""
    hands, truth = _told_hands(monkeypatch, "figure")
    late = slice(75, None)
    on = np.isfinite(hands[late, 0])
    assert np.mean(on) >= 0.9
    error = np.linalg.norm(hands[late] - truth[late], axis=1)
    assert float(np.nanmedian(error)) <= 0.04
    steps = np.linalg.norm(np.diff(hands[late], axis=0), axis=1)
    assert float(np.nanpercentile(steps, 90)) <= 0.02
    hands_k, _ = _told_hands(monkeypatch, "kalman")
    assert np.mean(np.isfinite(hands_k[late, 0])) < 1.0 / 3.0
    error_k = np.linalg.norm(hands_k[late] - truth[late], axis=1)
    assert float(np.nanpercentile(error_k, 90)) > 2.0 * float(np.nanpercentile(error, 90))
