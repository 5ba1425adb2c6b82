"""The thesis EKF configured as its author's code runs (``ekf-author``) on the author's own telemetry.

Data: ``tests/data/author/`` (orbit 1 of the author's simulator, README there). The author's EKF prior and
posterior are in the files; ``ekf-author`` is a configuration of our filter (estimators/thesis_ekf.py), not a
port, so matching them step by step checks every documented behaviour at once (SCENARIO.md, "The author's EKF
as its code runs").

Tolerances and their reasons:

* None and solarPanelDipole: the same arithmetic on the same inputs, so the prior and posterior agree to
  round-off. SCENARIO.md's independent replay reached 1e-12°; we measure 1.2e-12° / 3.1e-12° at most over the
  5,671 steps. Asserted: 1e-9° per step (three orders of round-off margin for another BLAS/CPU, far below any
  behavioural difference: a wrong ω_o digit drifts from step 16, a wrong Φ term by > 1e-6° within steps).
  The orbit mean (the thesis figure) to 1e-9° (the brief's 5 % holds a fortiori).
* Reflection: the covariance blows up (|P⁻| to 1.5e7, condition ~6e12) during the reflection, so the update is
  ill-conditioned and mathematically identical rewrites give orbit means of 15.953–16.005° (SCENARIO.md).
  Asserted: steps before the blow-up (≤ 250) to 1e-9°, the orbit mean within ±0.05° of the author's 15.9728°.
"""

import numpy as np
import pytest

from estimators import make
from studies.author_telemetry import load, replay_external
from testbed import metrics as M
from testbed.replay import replay
from testbed.telemetry_import import initial_state

ROUND_OFF_DEG = 1e-9
REFLECTION_MEAN_TOL_DEG = 0.05
REFLECTION_EXACT_STEPS = 250


def _angle(qa, qb):
    return M.attitude_error_deg(qa / np.linalg.norm(qa, axis=1)[:, None], qb / np.linalg.norm(qb, axis=1)[:, None])


class _Replay:
    def __init__(self, tel, outs):
        self.tel = tel
        self.q_bo = np.array([e.q_bo for e in outs])  # published: the prior (output="prior")
        self.q_post = np.array([e.extra["q_post"] for e in outs])
        self.w_post = np.array([e.extra["omega_post"] for e in outs])


@pytest.fixture(scope="module")
def replays():
    out = {}
    for fault in ("None", "solarPanelDipole", "Reflection"):
        tel = load(fault)
        est = make("ekf-author", inertia_kg_m2=np.asarray(tel.meta["inertia_kg_m2"]))
        t0, q0, w0 = initial_state(tel)
        est.reset(t0, q0, w0, np.eye(6))
        outs, _ = replay(tel, est.step)
        out[fault] = (tel, _Replay(tel, outs))
    return out


@pytest.mark.parametrize("fault", ["None", "solarPanelDipole"])
def test_ekf_author_reproduces_the_author_metric_and_prior(replays, fault):
    tel, h = replays[fault]
    author = float(np.mean(M.estimation_metric_deg(tel["q_bo"], tel["author_q_prior"])))
    # the metric recomputed from the saved prior is the author's own figure (its README §5: ≤ 7e-11° per step)
    assert abs(author - tel.meta["author_metric_mean_deg"]) < 1e-9
    ours = float(np.mean(M.estimation_metric_deg(tel["q_bo"], h.q_bo)))
    assert abs(ours - author) < ROUND_OFF_DEG, (ours, author)
    assert abs(ours - author) < 0.05 * author  # the 5 %
    assert np.max(_angle(h.q_bo, tel["author_q_prior"])) < ROUND_OFF_DEG


@pytest.mark.parametrize("fault", ["None", "solarPanelDipole"])
def test_ekf_author_posterior_step_by_step(replays, fault):
    tel, h = replays[fault]
    assert np.max(_angle(h.q_post, tel["author_q_post"])) < ROUND_OFF_DEG
    # rate: round-off relative to |ω| ≈ 1e-3 rad/s (measured 4e-16 rad/s)
    assert np.max(np.abs(h.w_post - tel["author_omega_post"])) < 1e-12


def test_ekf_author_reflection_within_the_ill_conditioned_spread(replays):
    tel, h = replays["Reflection"]
    early = slice(0, REFLECTION_EXACT_STEPS)
    assert np.max(_angle(h.q_bo[early], tel["author_q_prior"][early])) < ROUND_OFF_DEG
    ours = float(np.mean(M.estimation_metric_deg(tel["q_bo"], h.q_bo)))
    author = float(np.mean(M.estimation_metric_deg(tel["q_bo"], tel["author_q_prior"])))
    assert abs(ours - author) < REFLECTION_MEAN_TOL_DEG, (ours, author)


def test_metric_of_the_posterior_differs_from_the_prior_as_the_author_readme_says(replays):
    # README §5: a metric on the posterior would give 2.3176° (None) against the prior's 2.3217°
    tel, _ = replays["None"]
    post = float(np.mean(M.estimation_metric_deg(tel["q_bo"], tel["author_q_post"])))
    assert abs(post - 2.3176) < 5e-5  # the README's four decimals


def test_thesis_ekf_last_valid_is_the_dominant_difference(replays):
    """The ablation's main row as a check: ekf-thesis on the author's None run, with only the author's
    last-valid update switched on, carries most of the 2.32° (docs/results.md)."""
    tel, h = replays["None"]
    ours = replay_external(tel, make("ekf-thesis"))
    last = replay_external(tel, make("ekf-thesis", updates="last-valid"))
    m_ours = float(np.mean(M.estimation_metric_deg(tel["q_bo"], ours.q_bo)))
    m_last = float(np.mean(M.estimation_metric_deg(tel["q_bo"], last.q_bo)))
    m_author = float(np.mean(M.estimation_metric_deg(tel["q_bo"], h.q_bo)))
    # chained updates on the author's telemetry: well under the author's figure (the sensors' noise is
    # 0.2–0.7°, and R = 0.5 I over-weights the model), and switching the one behaviour moves most of the way
    assert m_ours < 0.5 * m_author, (m_ours, m_author)
    assert m_last - m_ours > 0.5 * (m_author - m_ours), (m_ours, m_last, m_author)
    # the ablation table the thesis-results study prints (studies.thesis_results.ABLATION, from
    # `python -m studies.author_telemetry`) matches the code to its printed precision (3 decimals)
    from studies.thesis_results import ABLATION

    rows = {r[0]: r[1] for r in ABLATION}
    assert abs(float(rows["baseline (metric)"].split()[0]) - m_ours) < 5e-4
    assert abs(float(rows["sequential updates: last valid only / chained"]) - (m_last - m_ours)) < 5e-4
