"""Contract checks run on every registered estimator (and on the docs' example estimator).

The checks themselves live in :mod:`estimators.check` (one implementation: ``python -m estimators.check
module:Class`` runs the same ones on a user's class). They run here on every entry of ``estimators.ESTIMATORS``:
the built-ins, those installed packages register through the ``attitude_fdir_testbed.estimators`` entry points, and
those of the modules named in the environment variable ``TESTBED_PLUGINS`` (comma-separated, imported before the
registry is read: ``TESTBED_PLUGINS=my_module python -m pytest tests/test_common.py``).
"""

import dataclasses
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from estimators import BUILTIN_NAMES, ESTIMATORS, MONITORED, check, clone, make, run
from estimators.examples.wahba_svd import SvdWahba
from testbed.interfaces import DIRECTION_SENSORS, Estimator
from testbed.plugins import import_plugins, parse_plugins

ROOT = Path(__file__).resolve().parents[1]
N_STEPS = check.N_STEPS

import_plugins(parse_plugins(os.environ.get("TESTBED_PLUGINS") or None))
FACTORIES = {name: (lambda n=name: make(n)) for name in ESTIMATORS}
FACTORIES["example-wahba-svd"] = SvdWahba


@pytest.fixture(scope="module")
def telemetry():
    return check.contract_telemetry(N_STEPS)


@pytest.fixture(scope="module")
def start(telemetry):
    return check.contract_start(telemetry)


def _reset(est, telemetry, start):
    q0, w0, P0 = start
    est.reset(float(telemetry["t_s"][0]), q0, w0, P0)


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_protocol_and_params(name):
    check.check_protocol(FACTORIES[name])


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_steps_shapes_covariance_and_determinism(name, telemetry, start):
    check.check_steps(FACTORIES[name], telemetry, start)


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_step_without_valid_measurement(name, telemetry, start):
    check.check_without_measurement(FACTORIES[name], telemetry, start)


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_non_finite_measurement_is_rejected_and_named(name, telemetry, start):
    check.check_non_finite_measurement(FACTORIES[name], telemetry, start)


@pytest.mark.parametrize("name", sorted(FACTORIES))
def test_bad_P0_rejected_naming_the_field(name, telemetry, start):
    check.check_bad_P0(FACTORIES[name], telemetry, start)


@pytest.mark.parametrize("radius", [np.nan, np.inf, 0.0, -6.9e6])
@pytest.mark.parametrize("name", ["mekf", "mekf-gm", "mekf-huber", "fg-l2"])
def test_bad_orbit_radius_raises_naming_the_field(name, radius, telemetry, start):
    """The MEKF family and the factor graph take the gravity-gradient coefficient μ/r³ from the onboard orbit
    radius: a radius that is not finite and positive is an onboard-model error, refused by name."""
    est = FACTORIES[name]()
    _reset(est, telemetry, start)
    est.step(0, telemetry.measurements(0), telemetry.controls(0))
    meas = dataclasses.replace(telemetry.measurements(1), orbit_radius_m=radius)
    with pytest.raises(ValueError, match="orbit_radius_m"):
        est.step(1, meas, telemetry.controls(0))


def test_registry_names_and_unknown_name():
    assert {"ekf-thesis", "ekf-matched", "mekf", "mekf-huber", "mekf-cauchy"} <= set(ESTIMATORS)
    with pytest.raises(ValueError, match="nope"):
        make("nope")
    with pytest.raises(ValueError, match="tuning"):
        make("ekf-thesis", tuning="bogus").reset(0.0, [0, 0, 0, 1], np.zeros(3), np.eye(6))


def test_run_wrapper_history(telemetry):
    h = run(telemetry, make("mekf"), rng=np.random.default_rng(1))
    assert h.q_bo.shape == (N_STEPS, 4) and h.P.shape == (N_STEPS, 6, 6) and h.cpu_s.shape == (N_STEPS,)
    assert set(h.nis) <= {*DIRECTION_SENSORS, "star"} and h.nis
    df = h.to_dataframe()
    assert len(df) == N_STEPS and {"q_bo_0", "P_5_5", "cpu_s", "nis_mag"} <= set(df.columns)
    # the same Generator seed gives the same run; the estimator passed in is not modified
    est = make("mekf")
    h2 = run(telemetry, est, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(h.q_bo, h2.q_bo)
    assert not hasattr(est, "q_")


# ------------------------------------------------------------------------------- docs/plugging-in.md
def _doc_blocks():
    text = (ROOT / "docs" / "plugging-in.md").read_text()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_docs_example_is_the_shipped_file_and_runs():
    blocks = _doc_blocks()
    example = (ROOT / "estimators" / "examples" / "wahba_svd.py").read_text()
    assert blocks[0] == example, "docs/plugging-in.md must show estimators/examples/wahba_svd.py verbatim"
    namespace: dict = {}
    exec(compile(blocks[0], "docs/plugging-in.md", "exec"), namespace)  # the page's code, as printed
    est = namespace["SvdWahba"]()
    assert isinstance(est, Estimator)


def test_docs_registration_snippet_runs(telemetry):
    from estimators import ESTIMATORS as registry

    before = dict(registry)
    try:
        for block in _doc_blocks()[1:]:
            exec(compile(block, "docs/plugging-in.md", "exec"), {})
        assert "wahba-svd" in registry
        h = run(telemetry, make("wahba-svd"), rng=np.random.default_rng(2))
        assert np.all(np.isfinite(h.q_bo))
    finally:
        registry.clear()
        registry.update(before)


# ------------------------------------------------------------------------------- plug-ins and entry points
def test_builtin_names_are_the_builtin_entries():
    """``estimators.BUILTIN_NAMES`` (what ``--help`` lists without importing any estimator) is the built-in set."""
    from estimators import _builtins

    assert tuple(_builtins()) == BUILTIN_NAMES


def test_factor_graph_names_and_lazy_imports(tmp_path):
    """The factor graphs are registered by name without importing gtsam (``FACTOR_GRAPH_NAMES``, exactly the
    configurations of ``FACTOR_GRAPH_CONFIGS``), and each lazily built entry is the configured class: a process
    that makes only the MEKF loads neither gtsam nor filterpy (issue 16, a worker's memory), one that makes
    ``fg-huber`` and ``ekf-author`` gets their configurations."""
    from estimators import FACTOR_GRAPH_NAMES
    from estimators.factor_graph import FACTOR_GRAPH_CONFIGS
    from estimators.thesis_ekf import AUTHOR_OPTIONS, ThesisEKF

    assert FACTOR_GRAPH_NAMES == tuple(FACTOR_GRAPH_CONFIGS)
    for name in FACTOR_GRAPH_NAMES:
        cls, kwargs = FACTOR_GRAPH_CONFIGS[name]
        est = make(name).estimator  # every factor graph runs monitored
        assert type(est) is cls and {k: est.get_params()[k] for k in kwargs} == kwargs
    author = make("ekf-author")
    assert type(author) is ThesisEKF and {k: author.get_params()[k] for k in AUTHOR_OPTIONS} == AUTHOR_OPTIONS
    assert make("ekf-matched").tuning == "matched" and make("ekf-thesis", tuning="matched").tuning == "matched"
    out = _python("import sys, estimators; estimators.make('mekf'); assert 'mekf-huber' in estimators.ESTIMATORS; "
                  "print(sorted(m for m in ('gtsam', 'filterpy') if m in sys.modules))", tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["[]"]


PLUGIN = '''
"""An out-of-tree estimator module: registers a configured copy of the docs' example."""
import estimators
from estimators.examples.wahba_svd import SvdWahba


class PlugWahba(SvdWahba):
    """The example estimator under another class name (a user's plug-in)."""


def register():
    estimators.register("ep-wahba", (PlugWahba, {"rate_sigma_rad_s": 2e-3}), replace=True)


estimators.register("plug-wahba", (PlugWahba, {"rate_sigma_rad_s": 5e-4}), replace=True)
'''


def write_plugin(folder: Path, module: str = "my_plugin_est", entry_point: bool = False) -> Path:
    """The plug-in module in ``folder`` and, with ``entry_point``, a ``*.dist-info`` that declares
    ``my_plugin_est:register`` in the estimators' entry-point group (what ``pip install`` of a package would
    write)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{module}.py").write_text(textwrap.dedent(PLUGIN))
    if entry_point:
        dist = folder / "my_plugin_est-1.0.dist-info"
        dist.mkdir(exist_ok=True)
        (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-plugin-est\nVersion: 1.0\n")
        (dist / "entry_points.txt").write_text(f"[attitude_fdir_testbed.estimators]\nwahba = {module}:register\n")
    return folder


def test_plugin_module_estimator_passes_the_contract(tmp_path, monkeypatch, telemetry):
    """A module named like ``--plugin`` registers an estimator; the same checks pass on it."""
    monkeypatch.syspath_prepend(str(write_plugin(tmp_path, "my_plugin_est_a")))
    before = dict(ESTIMATORS)
    try:
        import_plugins(["my_plugin_est_a"])
        assert "plug-wahba" in ESTIMATORS and make("plug-wahba").rate_sigma_rad_s == 5e-4
        results = check.run_checks(lambda: make("plug-wahba"), telemetry)
        assert [r.check for r in results] == list(check.CHECKS) and all(r.passed for r in results), results
    finally:
        ESTIMATORS.clear()
        ESTIMATORS.update(before)


def _python(code_or_args, tmp_path, extra_path=(), env_extra=None):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([*map(str, extra_path), str(ROOT)]), **(env_extra or {})}
    args = code_or_args if isinstance(code_or_args, list) else ["-c", code_or_args]
    return subprocess.run([sys.executable, *args], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=600)


def test_entry_point_registers_on_first_use_and_contract_tests_cover_it(tmp_path):
    """An installed distribution's entry point (a temporary ``*.dist-info`` on ``sys.path``) registers its estimator
    when the registry is first read; this file's parametrisation then includes it (collected in a fresh process)."""
    site = write_plugin(tmp_path / "site", entry_point=True)
    out = _python("import estimators; print('ep-wahba' in estimators.names(), 'ep-wahba' in estimators.ESTIMATORS, "
                  "estimators.make('ep-wahba').rate_sigma_rad_s)", tmp_path, [site])
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "True", "0.002"]  # not loaded before first use; then registered
    col = _python(["-m", "pytest", str(ROOT / "tests" / "test_common.py"), "--collect-only", "-q", "-k",
                   "protocol"], tmp_path, [site])
    assert "test_protocol_and_params[ep-wahba]" in col.stdout, col.stdout[-2000:]


def test_plugins_env_variable_reaches_the_parametrisation(tmp_path):
    site = write_plugin(tmp_path / "site", "my_plugin_est_b")
    col = _python(["-m", "pytest", str(ROOT / "tests" / "test_common.py"), "--collect-only", "-q", "-k",
                   "protocol"], tmp_path, [site], {"TESTBED_PLUGINS": "my_plugin_est_b"})
    assert "test_protocol_and_params[plug-wahba]" in col.stdout, col.stdout[-2000:]


def test_check_cli_passes_a_good_estimator_and_fails_a_broken_one(tmp_path):
    """``python -m estimators.check`` exits 0 on the docs' example, 1 on a class that breaks the contract (its
    reset accepts any P0), 2 on a spec that does not import."""
    good = _python(["-m", "estimators.check", "estimators.examples.wahba_svd:SvdWahba", "--param",
                    "rate_sigma_rad_s=0.002"], tmp_path)
    assert good.returncode == 0, good.stdout + good.stderr
    assert good.stdout.count("PASS") == len(check.CHECKS)
    (tmp_path / "broken_est.py").write_text(textwrap.dedent('''
        from estimators.examples.wahba_svd import SvdWahba

        class NoP0Check(SvdWahba):
            def reset(self, t_s, q_bo, omega_bi_b, P0):
                import numpy as np
                super().reset(t_s, q_bo, omega_bi_b, np.eye(6) * 1e-4)
        '''))
    bad = _python(["-m", "estimators.check", "broken_est:NoP0Check"], tmp_path, [tmp_path])
    assert bad.returncode == 1, bad.stdout + bad.stderr
    assert "FAIL  bad-P0" in bad.stdout and "reset accepted it" in bad.stdout
    missing = _python(["-m", "estimators.check", "no_such_module_xyz:Thing"], tmp_path)
    assert missing.returncode == 2 and "no_such_module_xyz" in missing.stderr


# ------------------------------------------------------------------------------- issue 14: new estimators
@pytest.mark.parametrize("name", sorted(n for n in ESTIMATORS if n in MONITORED or n.endswith("+mon")))
def test_monitored_estimators_publish_their_monitor_state(name, telemetry, start):
    """Every monitored registry entry publishes ``extra["monitor"]`` each step (detections, re-initialisation,
    counts); a clone owns its own copy of the wrapped estimator."""
    est = FACTORIES[name]()
    twin = clone(est)
    assert twin.estimator is not est.estimator
    _reset(est, telemetry, start)
    for k in range(5):
        e = est.step(k, telemetry.measurements(k), telemetry.controls(k - 1) if k else telemetry.controls(0))
        mon = e.extra["monitor"]
        assert isinstance(mon["detect"], tuple) and isinstance(mon["reinit"], bool)
        assert mon["n_reinit"] <= mon["n_detect"] <= k + 1
    assert not hasattr(est.estimator, "q_") and not hasattr(est.estimator, "smoother_")  # the configured one


def test_adaptive_mekf_publishes_its_psd(telemetry, start):
    """mekf-adaptive publishes the adapted torque PSD, within its bounds (α ∈ [1e-2, 1e4] × the default)."""
    est = make("mekf-adaptive")
    _reset(est, telemetry, start)
    for k in range(N_STEPS):
        e = est.step(k, telemetry.measurements(k), telemetry.controls(k - 1) if k else telemetry.controls(0))
    q0 = est.torque_psd_Nm2s
    assert 1e-2 * q0 <= e.extra["torque_psd_Nm2s"] <= 1e4 * q0
